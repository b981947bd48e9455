"""The stack on Docker Swarm, in the one-node form of deploy/README.md's multi-machine recipe.

The recipe: `docker swarm init`, a label per role on the nodes (ducf.cloud, ducf.site-A … D), the
images built on the node, `ducf keys init`, `docker stack deploy -c deploy/docker-stack.yml`. Here one
node carries every label, so every service lands on it; the test checks that each task was placed by
its label, that the overlay networks keep the sites apart as in compose, and that the federation
completes its rounds. A swarm the test did not create is used as it is and left so (only the labels
it added are removed); one it created is left with `swarm leave --force`.
"""

from __future__ import annotations

import json
import subprocess
import uuid

import pytest

from deploy.compose_driver import ROOT, Deployment, compose_env, connection_probe, reached, wait_for

SITES = ("A", "B", "C", "D")
LABELS = ["ducf.cloud=true", *(f"ducf.site-{x}=true" for x in SITES)]
ROUNDS = 3

pytestmark = [pytest.mark.docker, pytest.mark.integration]


def docker(*argv: str, timeout: float = 120, check: bool = True, env: dict | None = None) -> subprocess.CompletedProcess:
    r = subprocess.run(["docker", *argv], cwd=ROOT, capture_output=True, text=True, timeout=timeout, env=env)
    if check and r.returncode != 0:
        raise AssertionError(f"docker {' '.join(argv)} exited {r.returncode}: {r.stderr[-3000:]}")
    return r


@pytest.fixture(scope="module")
def stack(docker_engine, tmp_path_factory):
    env = compose_env(tmp_path_factory.mktemp("swarm"), f"[federation]\nrounds = {ROUNDS}\n", "ducfswarmbuild")
    # the images, built on the node as the recipe says (cached: the compose tests built them)
    Deployment(["-f", "deploy/docker-compose.yml"], env).compose("build", timeout=1800)
    created = docker("info", "--format", "{{.Swarm.LocalNodeState}}").stdout.strip() != "active"
    if created:
        docker("swarm", "init", "--advertise-addr", "127.0.0.1")
    node = docker("node", "inspect", "self", "--format", "{{.ID}}").stdout.strip()
    for label in LABELS:
        docker("node", "update", "--label-add", label, node)
    name = f"ducfswarm{uuid.uuid4().hex[:6]}"
    try:
        docker("stack", "deploy", "-c", "deploy/docker-stack.yml", name, env=env, timeout=300)
        yield name
    finally:
        logs = docker("service", "logs", "--tail", "40", f"{name}_aggregator", check=False, timeout=60)
        print(f"==== {name}_aggregator logs ====\n{logs.stdout[-4000:]}{logs.stderr[-2000:]}")
        docker("stack", "rm", name, check=False, timeout=300)
        wait_for(lambda: not docker("ps", "-aq", "--filter", f"label=com.docker.stack.namespace={name}", check=False).stdout.strip(),
                 180, "the stack's containers to go", poll_s=3)
        for label in LABELS:
            docker("node", "update", "--label-rm", label.split("=")[0], node, check=False)
        if created:
            docker("swarm", "leave", "--force", check=False, timeout=120)
        for volume in docker("volume", "ls", "-q", "--filter", f"label=com.docker.stack.namespace={name}", check=False).stdout.split():
            docker("volume", "rm", volume, check=False)


def task_container(stack: str, service: str) -> str | None:
    ids = docker("ps", "-q", "--filter", f"label=com.docker.swarm.service.name={stack}_{service}").stdout.split()
    return ids[0] if ids else None


def health(stack: str, service: str) -> dict | None:
    cid = task_container(stack, service)
    if cid is None:
        return None
    r = docker("exec", cid, "cat", "/tmp/ducf-health.json", check=False, timeout=60)
    try:
        return json.loads(r.stdout) if r.returncode == 0 else None
    except ValueError:
        return None


def test_the_stack_completes_its_rounds_with_every_task_placed_by_its_label(stack):
    agg = wait_for(lambda: (lambda h: h if h and h.get("next_round", 0) >= ROUNDS else None)(health(stack, "aggregator")), 900,
                   f"{ROUNDS} rounds on the swarm", poll_s=5)
    assert [r["round"] for r in agg["rounds"]] == list(range(ROUNDS))
    assert sorted(agg["rounds"][-1]["intersections"]) == list(SITES)
    rows = [json.loads(line) for line in docker("service", "ls", "--filter", f"label=com.docker.stack.namespace={stack}",
                                                "--format", "{{json .}}").stdout.splitlines()]
    assert len(rows) == 1 + 1 + 3 * len(SITES), [r["Name"] for r in rows]
    assert all(r["Replicas"] == "1/1" for r in rows), {r["Name"]: r["Replicas"] for r in rows}
    for row in rows:
        spec = json.loads(docker("service", "inspect", row["Name"]).stdout)[0]["Spec"]
        constraints = spec["TaskTemplate"]["Placement"]["Constraints"]
        service = row["Name"].removeprefix(f"{stack}_")
        want = "node.labels.ducf.cloud == true" if service in ("zenohd", "aggregator") else \
            f"node.labels.ducf.site-{service.rsplit('-', 1)[1]} == true"
        assert constraints == [want], (service, constraints)


def test_the_overlay_networks_keep_the_sites_apart(stack):
    cid = task_container(stack, "vehicle-D")
    nets = json.loads(docker("inspect", "-f", "{{json .NetworkSettings.Networks}}", cid).stdout)
    assert set(nets) == {f"{stack}_site-D"}, set(nets)
    probe = connection_probe([(host, 7447) for host in ("zenohd", "aggregator", "zenohd-D")])
    hosts = [host for host, _ in reached(docker("exec", cid, "python", "-c", probe, timeout=60).stdout)]
    assert hosts == ["zenohd-D"], hosts
