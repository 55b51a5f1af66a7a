# Prefect deployments of rover-vision's flows. Register them with
#   prefect deploy --all --prefect-file deployments.yaml
# and serve them with a process worker on the pool below:
#   prefect worker start --pool rover-vision
# The worker runs in a checkout of this repository with its .venv (scripts/bootstrap).
name: rover-vision
prefect-version: 3.9.4

pull:
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ $ROVER_VISION_CHECKOUT }}"

deployments:
  - name: nightly
    description: Ingest the night's NavCam archive drop into the artifact store.
    entrypoint: flows/nightly.py:nightly
    work_pool:
      name: rover-vision
    parameters:
      drop: s3://rover-vision-archive/incoming/latest
      store: s3://rover-vision-store/pipeline
      pair_window_s: 120.0
    schedules:
      - cron: "30 2 * * *"
        timezone: UTC
        slug: nightly-drop
        active: true
