"""What the tests marked docker share: the engine check, and every deployment's logs on a failure."""

from __future__ import annotations

import os

import pytest

from deploy.compose_driver import Deployment, docker_available


@pytest.fixture(scope="module")
def docker_engine():
    """Skip, saying why, where no Docker engine with the compose plugin answers; fail instead under
    DUCF_REQUIRE_DOCKER=1 (CI), where these tests must run."""
    problem = docker_available()
    if problem is not None:
        if os.environ.get("DUCF_REQUIRE_DOCKER") == "1":
            pytest.fail(f"DUCF_REQUIRE_DOCKER=1 but no Docker engine: {problem}")
        pytest.skip(f"no Docker engine here ({problem}): run ../shared/bin/docker-setup.sh to run the tests marked docker")


@pytest.fixture(autouse=True)
def deployment_logs_on_failure(request):
    """Every service's logs in the report of a test that failed, for each deployment it used."""
    yield
    report = getattr(request.node, "rep_call", None)
    if report is not None and report.failed:
        for name, value in getattr(request.node, "funcargs", {}).items():
            if isinstance(value, Deployment):
                print(f"==== docker compose logs ({name}) ====\n{value.logs()}")
