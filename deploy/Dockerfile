# Two images from one Dockerfile, built from the repository root (the context .dockerignore trims):
#
#   lean     `ducf vehicle`, `ducf aggregator`, `ducf router`, `ducf status`, `ducf health`, `ducf sim`,
#            `ducf eval`, `ducf chaos`: numpy, numba and Zenoh, no torch (vehicle interactors and the
#            aggregator never import it)
#   trainer  everything: what the lean image has plus torch, matplotlib, the edge trainer and the experiments
#            (`ducf trainer`, `ducf up`, `ducf experiment` too)
#
#   docker build -f deploy/Dockerfile --target lean    -t ducf-lean:local .
#   docker build -f deploy/Dockerfile --target trainer -t ducf-trainer:local .
#   docker compose -f deploy/docker-compose.yml up -d --build      # builds both, once each
#
# Dependencies are installed from pyproject.toml before the code is copied, so a code change rebuilds
# only the last layers. No tests, runs, venvs or certificates reach the image (.dockerignore; the
# secure compose profile mounts each service's own key at run time).
FROM python:3.11-slim AS base

# No PYTHONDONTWRITEBYTECODE: the lean dependencies are installed without byte code (57 MB less), and
# each container compiles what it imports once, into its own layer.
ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    DUCF_HEALTH_FILE=/tmp/ducf-health.json

# Optional: an extra package index, e.g. one serving CPU-only torch wheels for a much smaller trainer
# image (docker build --build-arg PIP_EXTRA_INDEX_URL=...). pip reads it from the environment.
ARG PIP_EXTRA_INDEX_URL

WORKDIR /app
COPY pyproject.toml ./
RUN mkdir -p /data/experience /data/checkpoints /config
# The processes run as root in the container so that they can read the certificates and keys the
# secure profile bind-mounts with the host's owner and mode 0600.
# No ENTRYPOINT: a compose service's command is a whole argv (`ducf vehicle --intersection A …`).
CMD ["ducf", "--help"]

FROM base AS lean
# The lean dependencies: pyproject.toml's, less the trainer's and the experiments' (one list, not two),
# without byte code and without the packages' own test suites (the goal is an image of at most 500 MB).
RUN python -c "import tomllib; d = tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']; \
print('\n'.join(x for x in d if x.split('>')[0].split('=')[0].strip() not in ('torch', 'matplotlib')))" > /tmp/lean.txt \
    && pip install --no-compile -r /tmp/lean.txt \
    && find "$(python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')" -depth -type d -name tests -exec rm -rf {} +
COPY README.md ./
COPY common/ common/
COPY vehicle_interactor/ vehicle_interactor/
COPY cloud_aggregator/ cloud_aggregator/
COPY deploy/*.py deploy/
RUN pip install --no-deps .

# Not FROM lean: the torch layer then depends on pyproject.toml alone, and a code change rebuilds
# only the layers below it.
FROM base AS trainer
ENV PYTHONDONTWRITEBYTECODE=1
RUN python -c "import tomllib; d = tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']; \
print('\n'.join(d))" > /tmp/all.txt && pip install -r /tmp/all.txt
COPY README.md ./
COPY common/ common/
COPY vehicle_interactor/ vehicle_interactor/
COPY edge_trainer/ edge_trainer/
COPY cloud_aggregator/ cloud_aggregator/
COPY experiments/ experiments/
COPY deploy/*.py deploy/
# The install line of README.md, section "Set up and run (fresh machine, Python 3.11)": `pip install .`
# (the tests use `pip install -e ".[test]"`). tests/unit/test_deploy_files.py checks that the two agree.
RUN pip install .
