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
    description: The night's NavCam archive drop to products, pairs, detections and the objects table.
    entrypoint: roverpipeline/flows/nightly.py:nightly
    work_pool:
      name: rover-vision
    parameters:
      drop: s3://rover-vision-archive/incoming/latest
      store: s3://rover-vision-store/pipeline
      pair_window_s: 120.0
      dask: null
      part_pairs: 16
    schedules:
      - cron: "30 2 * * *"
        timezone: UTC
        slug: nightly-drop
        active: true

  - name: retrain-distances
    description: Rebuild the distance network's training sets from every pair the store holds (one per rig), train both variants (paper, physics) and promote each only where it beats the rig's current network on the same held-out pairs.
    entrypoint: roverpipeline/flows/retrain.py:retrain_distances
    work_pool:
      name: rover-vision
    parameters:
      drop: null
      store: s3://rover-vision-store/pipeline
      out: /data/rover-vision/distance-networks
      variants: [paper, physics]
      rig_id: null
    schedules:
      - cron: "0 3 * * 6"
        timezone: UTC
        slug: weekly-retrain
        active: true

  - name: reconstruct-sites
    description: Reconstruct every landing site of the week's drop (frames placed by stereo odometry, fused cloud, mesh, DEM, hazard maps, cross-checks) and write each site's files (PLY, GeoTIFF, PNG, checks.json) under out/<site id>/; run it on demand with site set to one site id, or a "START/END" window, to redo one site.
    entrypoint: roverpipeline/flows/reconstruct.py:reconstruct
    work_pool:
      name: rover-vision
    parameters:
      drop: s3://rover-vision-archive/incoming/week
      store: s3://rover-vision-store/pipeline
      out: s3://rover-vision-store/sites
      site: null
      poses: odometry
    schedules:
      - cron: "0 4 * * 0"
        timezone: UTC
        slug: weekly-sites
        active: true

  - name: train-detector
    description: Train the YOLO11n detector on the YOLO data set and score it (run on demand, ideally on a GPU worker).
    entrypoint: roverpipeline/flows/train_detector.py:train_detector
    work_pool:
      name: rover-vision
    parameters:
      data: /data/rover-vision/detector/data.yaml
      out: /data/rover-vision/detector/run
      eval_synth: /data/rover-vision/detector/synth
      eval_coco: /data/rover-vision/detector/change/test
