# One image for every DUCF tier: `ducf aggregator`, `ducf trainer …`, `ducf vehicle …` (and `ducf
# status` for health checks). The Zenoh router is not in it: compose runs the official
# eclipse/zenoh image for that.
#
#   docker build -f deploy/Dockerfile -t ducf:local .        # from the repository root
#   docker compose -f deploy/docker-compose.yml up -d        # builds it too
#
# Only the Python packages are copied in: no tests, runs or certificates (deploy/certs/ holds
# private keys; the secure compose profile mounts each service's own key at run time instead).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# Optional: an extra package index, e.g. one serving CPU-only torch wheels for a much smaller
# image (docker build --build-arg PIP_EXTRA_INDEX_URL=...). pip reads it from the environment, so
# the install line below stays the README's.
ARG PIP_EXTRA_INDEX_URL

WORKDIR /app
COPY pyproject.toml README.md ./
COPY common/ common/
COPY vehicle_interactor/ vehicle_interactor/
COPY edge_trainer/ edge_trainer/
COPY cloud_aggregator/ cloud_aggregator/
COPY deploy/*.py deploy/

# The install line of README.md, section "Set up and run (fresh machine, Python 3.11)": `pip install .`
# for running (the tests use `pip install -e ".[test]"`). tests/unit/test_deploy_files.py checks
# that the two agree.
RUN pip install .

# Experience stores and checkpoints live on named volumes mounted under /data (docker-compose.yml).
# The processes run as root in the container so that they can read the certificates and keys the
# secure profile bind-mounts with the host's owner and mode 0600.
RUN mkdir -p /data/experience /data/checkpoints /config

# No ENTRYPOINT: a compose service's command is a whole argv (`ducf trainer --intersection A …`).
CMD ["ducf", "--help"]
