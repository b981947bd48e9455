"""The compose deployment, measured as a user meets it: build time and image sizes, time from `up` to a
healthy federation and to its last round, memory per container, and a trainer's restart after SIGKILL.

    python benchmarks/bench_compose.py                  # cached build, 10 rounds (the README's figures)
    python benchmarks/bench_compose.py --no-cache       # the build from scratch (downloads torch)
    python benchmarks/bench_compose.py --quick          # 2 rounds, no kill

Runs `docker compose -f deploy/docker-compose.yml …` from the repository root under its own project name
(so a deployment of yours is left alone), prints what it measured and, with --json FILE, writes it;
it takes the deployment down with its volumes at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FILES = ["-f", "deploy/docker-compose.yml"]


def sh(argv: list[str], env: dict, timeout: float = 1800, check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
    if check and r.returncode != 0:
        sys.exit(f"{' '.join(argv)} exited {r.returncode}: {r.stderr[-2000:]}")
    return r


def health(service: str, env: dict) -> dict:
    r = sh(["docker", "compose", *FILES, "exec", "-T", service, "cat", "/tmp/ducf-health.json"], env, 60, check=False)
    try:
        return json.loads(r.stdout) if r.returncode == 0 else {}
    except ValueError:
        return {}


def wait(predicate, timeout_s: float) -> float:
    start = time.monotonic()
    while not predicate():
        if time.monotonic() - start > timeout_s:
            sys.exit("timed out")
        time.sleep(1.0)
    return time.monotonic() - start


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--no-cache", action="store_true", help="build the images from scratch")
    ap.add_argument("--quick", action="store_true", help="2 rounds and no kill")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    rounds = 2 if args.quick else args.rounds
    tmp = Path(tempfile.mkdtemp())
    (tmp / "ducf.toml").write_text(f"[federation]\nrounds = {rounds}\n")
    sh(["ducf", "keys", "init", str(tmp / "keys")], dict(os.environ))
    env = dict(os.environ, COMPOSE_PROJECT_NAME="ducfbench", DUCF_TOML=str(tmp / "ducf.toml"), DUCF_KEYS=str(tmp / "keys"))
    out: dict = {"rounds": rounds}
    try:
        t = time.monotonic()
        sh(["docker", "compose", *FILES, "build", *(["--no-cache"] if args.no_cache else [])], env)
        out["build_s" + ("_no_cache" if args.no_cache else "_cached")] = round(time.monotonic() - t, 1)
        out["image_mb"] = {img: round(int(sh(["docker", "image", "inspect", "-f", "{{.Size}}", img], env).stdout) / 1e6)
                           for img in ("ducf-lean:local", "ducf-trainer:local")}
        t = time.monotonic()
        sh(["docker", "compose", *FILES, "up", "-d", "--wait", "--wait-timeout", "600"], env)
        out["up_wait_s"] = round(time.monotonic() - t, 1)
        killed = None
        if not args.quick:
            wait(lambda: health("aggregator", env).get("next_round", 0) >= 2, 600)
            cid = sh(["docker", "compose", *FILES, "ps", "-q", "trainer-B"], env).stdout.strip()
            init = sh(["docker", "inspect", "-f", "{{.State.Pid}}", cid], env).stdout.strip()
            child = int(sh(["pgrep", "-P", init], env).stdout.split()[0])
            first = health("trainer-B", env)["started_at"]
            killed = time.monotonic()
            os.kill(child, signal.SIGKILL)
            out["trainer_restart_to_in_run_s"] = round(wait(
                lambda: (h := health("trainer-B", env)).get("started_at", first) != first and h.get("in_run"), 600), 1)
            out["restart_count_trainer_B"] = int(sh(["docker", "inspect", "-f", "{{.RestartCount}}", cid], env).stdout)
        wait(lambda: health("aggregator", env).get("next_round", 0) >= rounds, 1800)
        out["up_to_last_round_s"] = round(time.monotonic() - t, 1)
        stats = sh(["docker", "stats", "--no-stream", "--format", "{{.Name}} {{.MemUsage}}"], env).stdout
        out["memory"] = {line.split()[0].removeprefix("ducfbench-").removesuffix("-1"): line.split()[1]
                         for line in stats.splitlines() if line.startswith("ducfbench-")}
        agg = health("aggregator", env)
        out["round_seconds"] = [r["seconds"] for r in agg.get("rounds", [])]
        out["kill"] = None if killed is None else "trainer-B's ducf process, SIGKILL from the host, in round 2"
    finally:
        sh(["docker", "compose", *FILES, "down", "-v"], env, 600, check=False)
    print(json.dumps(out, indent=1))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
