"""deployments.yaml names real flows with parameters they accept."""

from __future__ import annotations

import importlib
import inspect
from pathlib import Path

import yaml

DEPLOYMENTS = Path(__file__).resolve().parents[1] / "deployments.yaml"


def test_every_deployment_points_at_a_flow_and_its_parameters():
    spec = yaml.safe_load(DEPLOYMENTS.read_text())
    assert spec["deployments"]
    for deployment in spec["deployments"]:
        path, name = deployment["entrypoint"].split(":")
        module = importlib.import_module(path.removesuffix(".py").replace("/", "."))
        flow = getattr(module, name)
        accepted = set(inspect.signature(flow.fn).parameters)
        assert set(deployment["parameters"]) <= accepted, deployment["name"]
        required = {
            p
            for p, v in inspect.signature(flow.fn).parameters.items()
            if v.default is inspect.Parameter.empty
        }
        assert required <= set(deployment["parameters"]), deployment["name"]
        for schedule in deployment.get("schedules", []):
            assert len(schedule["cron"].split()) == 5 and schedule["timezone"] == "UTC"
