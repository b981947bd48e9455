# DUCF on one Docker host, shaped as the paper draws it: a cloud Zenoh router with the cloud
# aggregator, and four intersection sites A–D at 300 / 900 / 1500 / 2100 veh/lane/hour, each with its
# own Zenoh router, its edge trainer and its vehicle interactor. Each site router connects to the
# cloud router (the routers mesh); Zenoh then routes a message only to where it is subscribed, so a
# site's experience stays on its site router and only updates, rounds and models cross to the cloud.
# (`ducf up --topology edge-cloud` runs the same shape on one machine and measures each link.)
#
#   docker compose -f deploy/docker-compose.yml up -d --build --wait   # returns once every service is healthy
#   docker compose -f deploy/docker-compose.yml ps                 # health of every service
#   docker compose -f deploy/docker-compose.yml logs -f aggregator # one JSON object per log line
#   ducf status --connect tcp/127.0.0.1:7447                       # from the host (loopback only): every site's nodes
#
# Secured variant (mutual TLS, access control by certificate common name; one router, the cloud one —
# the site routers are left off, see docker-compose.secure.yml):
#   deploy/make_certs.sh                                           # once: CA + certs in deploy/certs/
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.secure.yml up -d --build
#
# Configuration. Every DUCF service reads the TOML file DUCF_CONFIG=/config/ducf.toml, mounted from
# deploy/ducf.toml (or from the file named by $DUCF_TOML), and connects to DUCF_CONNECT: its site's
# router (tcp/zenohd-X:7447), the aggregator the cloud router (tcp/zenohd:7447). What differs per
# service (intersection, density, where its state lives) is on its command line;
# `--set section.key=value` there wins over the TOML file.
# Signatures. The aggregator signs its round starts and global models, each trainer its updates and
# edge models, and every service verifies them against public.json (common/signing.py). Make the key
# set once with `ducf keys init deploy/keys` (or point $DUCF_KEYS at another directory); each service
# mounts public.json and, if it signs, its own key only.
# State. Each trainer's experience store (store.path) is on its own named volume, the aggregator's
# checkpoints (federation.checkpoint_dir) on another: `docker compose down` keeps them, and a
# restarted service resumes from them; `down -v` deletes them.
# Images. Two, built once each from deploy/Dockerfile: ducf-lean:local (no torch) for the vehicle
# interactors and the aggregator, ducf-trainer:local for the trainers. Only one service per image
# carries the `build:` section (the aggregator, trainer-A); the others name the image.
# Health. `ducf health` reads the daemon's own health file (common/health.py): a trainer is healthy
# when it takes part in the aggregator's run, a vehicle interactor when it drives a model, the
# aggregator when it holds its run id. Every daemon waits for its router and retries, so start order
# is only a matter of speed: the DUCF services start once their router accepts connections, and
# `up --wait` returns when the federation is really up.

name: ducf

x-lean: &lean
  image: ducf-lean:local
  pull_policy: never          # built here (the aggregator's build section), never pulled
  restart: unless-stopped
  init: true
  # SIGTERM first: trainers write their store and the aggregator its checkpoint before they exit.
  stop_grace_period: 30s

x-trainer: &trainer
  <<: *lean
  image: ducf-trainer:local
  pull_policy: never          # built by trainer-A's build section

x-build-lean: &build-lean
  context: ..
  dockerfile: deploy/Dockerfile
  target: lean

x-build-trainer: &build-trainer
  context: ..
  dockerfile: deploy/Dockerfile
  target: trainer

# Every router: the official image (the eclipse-zenoh Python package's version) with our config.
# zenohd turns its admin space (@/**: sessions, links, metrics) on read-only whatever the config
# says; no DUCF process reads it, so nobody may: every router command ends with
# `--adminspace-permissions none`.
x-router: &router
  image: eclipse/zenoh:1.10.2
  restart: unless-stopped
  environment:
    RUST_LOG: info
  volumes:
    - ./zenohd.json5:/etc/zenoh/zenohd.json5:ro
  healthcheck:
    # A TCP connect with nc: the router accepts sessions.
    test: ["CMD-SHELL", "nc -z 127.0.0.1 7447"]
    interval: 5s
    timeout: 5s
    retries: 3
    start_period: 5s

# `ducf health` exits 0 when the daemon's health file is fresh and it is ready for its role. A trainer
# joins the run once the aggregator has its quorum, a vehicle drives a model once its trainer has
# trained: start_period covers that.
x-healthcheck: &healthcheck
  test: ["CMD", "ducf", "health"]
  interval: 5s
  timeout: 10s
  retries: 3
  start_period: 240s

services:
  # ---- the cloud: its router (every site router connects here) and the aggregator
  zenohd:
    <<: *router
    command: ["-c", "/etc/zenoh/zenohd.json5", "--adminspace-permissions", "none"]
    ports:
      - "127.0.0.1:7447:7447"      # for `ducf status` and tools on the host only
    networks: [cloud, uplink-A, uplink-B, uplink-C, uplink-D]

  aggregator:
    <<: *lean
    build: *build-lean
    command: ["ducf", "aggregator", "--log-json",
              "--set", "federation.checkpoint_dir=/data/checkpoints",
              "--set", "federation.expected_trainers=4", "--set", "federation.linger=true",
              "--set", "security.trusted_keys=/keys/public.json", "--set", "security.signing_key=/keys/aggregator.key"]
    environment:
      DUCF_CONNECT: tcp/zenohd:7447
      DUCF_CONFIG: /config/ducf.toml
      DUCF_METRICS_PORT: "9464"  # /metrics (common/metrics.py): what the monitoring profile scrapes
      DUCF_METRICS_HOST: 0.0.0.0
    depends_on:
      zenohd:
        condition: service_healthy
    volumes:
      - ${DUCF_TOML:-./ducf.toml}:/config/ducf.toml:ro
      - checkpoints:/data/checkpoints
      - ${DUCF_KEYS:-./keys}/public.json:/keys/public.json:ro
      - ${DUCF_KEYS:-./keys}/aggregator.key:/keys/aggregator.key:ro
    healthcheck: *healthcheck
    networks: [cloud]

  # ---- intersection A: 300 veh/lane/hour: its router, edge trainer and vehicle interactor
  zenohd-A:
    <<: *router
    command: ["-c", "/etc/zenoh/zenohd.json5", "--connect", "tcp/zenohd:7447", "--adminspace-permissions", "none"]
    networks: [site-A, uplink-A]

  trainer-A:
    <<: *trainer
    build: *build-trainer
    environment:
      DUCF_CONNECT: tcp/zenohd-A:7447
      DUCF_CONFIG: /config/ducf.toml
      DUCF_METRICS_PORT: "9464"  # /metrics (common/metrics.py): what the monitoring profile scrapes
      DUCF_METRICS_HOST: 0.0.0.0
    command: ["ducf", "trainer", "--intersection", "A", "--density", "300", "--log-json",
              "--set", "store.path=/data/experience",
              "--set", "security.trusted_keys=/keys/public.json", "--set", "security.signing_key=/keys/trainer-A.key"]
    depends_on:
      zenohd-A:
        condition: service_healthy
    volumes:
      - ${DUCF_TOML:-./ducf.toml}:/config/ducf.toml:ro
      - experience-A:/data/experience
      - ${DUCF_KEYS:-./keys}/public.json:/keys/public.json:ro
      - ${DUCF_KEYS:-./keys}/trainer-A.key:/keys/trainer-A.key:ro
    healthcheck: *healthcheck
    networks: [site-A]

  vehicle-A:
    <<: *lean
    environment:
      DUCF_CONNECT: tcp/zenohd-A:7447
      DUCF_CONFIG: /config/ducf.toml
      DUCF_METRICS_PORT: "9464"  # /metrics (common/metrics.py): what the monitoring profile scrapes
      DUCF_METRICS_HOST: 0.0.0.0
    command: ["ducf", "vehicle", "--intersection", "A", "--density", "300", "--log-json",
              "--set", "security.trusted_keys=/keys/public.json"]
    depends_on:
      zenohd-A:
        condition: service_healthy
    volumes:
      - ${DUCF_TOML:-./ducf.toml}:/config/ducf.toml:ro
      - ${DUCF_KEYS:-./keys}/public.json:/keys/public.json:ro
    healthcheck: *healthcheck
    networks: [site-A]

  # ---- intersection B: 900 veh/lane/hour: its router, edge trainer and vehicle interactor
  zenohd-B:
    <<: *router
    command: ["-c", "/etc/zenoh/zenohd.json5", "--connect", "tcp/zenohd:7447", "--adminspace-permissions", "none"]
    networks: [site-B, uplink-B]

  trainer-B:
    <<: *trainer
    environment:
      DUCF_CONNECT: tcp/zenohd-B:7447
      DUCF_CONFIG: /config/ducf.toml
      DUCF_METRICS_PORT: "9464"  # /metrics (common/metrics.py): what the monitoring profile scrapes
      DUCF_METRICS_HOST: 0.0.0.0
    command: ["ducf", "trainer", "--intersection", "B", "--density", "900", "--log-json",
              "--set", "store.path=/data/experience",
              "--set", "security.trusted_keys=/keys/public.json", "--set", "security.signing_key=/keys/trainer-B.key"]
    depends_on:
      zenohd-B:
        condition: service_healthy
    volumes:
      - ${DUCF_TOML:-./ducf.toml}:/config/ducf.toml:ro
      - experience-B:/data/experience
      - ${DUCF_KEYS:-./keys}/public.json:/keys/public.json:ro
      - ${DUCF_KEYS:-./keys}/trainer-B.key:/keys/trainer-B.key:ro
    healthcheck: *healthcheck
    networks: [site-B]

  vehicle-B:
    <<: *lean
    environment:
      DUCF_CONNECT: tcp/zenohd-B:7447
      DUCF_CONFIG: /config/ducf.toml
      DUCF_METRICS_PORT: "9464"  # /metrics (common/metrics.py): what the monitoring profile scrapes
      DUCF_METRICS_HOST: 0.0.0.0
    command: ["ducf", "vehicle", "--intersection", "B", "--density", "900", "--log-json",
              "--set", "security.trusted_keys=/keys/public.json"]
    depends_on:
      zenohd-B:
        condition: service_healthy
    volumes:
      - ${DUCF_TOML:-./ducf.toml}:/config/ducf.toml:ro
      - ${DUCF_KEYS:-./keys}/public.json:/keys/public.json:ro
    healthcheck: *healthcheck
    networks: [site-B]

  # ---- intersection C: 1500 veh/lane/hour: its router, edge trainer and vehicle interactor
  zenohd-C:
    <<: *router
    command: ["-c", "/etc/zenoh/zenohd.json5", "--connect", "tcp/zenohd:7447", "--adminspace-permissions", "none"]
    networks: [site-C, uplink-C]

  trainer-C:
    <<: *trainer
    environment:
      DUCF_CONNECT: tcp/zenohd-C:7447
      DUCF_CONFIG: /config/ducf.toml
      DUCF_METRICS_PORT: "9464"  # /metrics (common/metrics.py): what the monitoring profile scrapes
      DUCF_METRICS_HOST: 0.0.0.0
    command: ["ducf", "trainer", "--intersection", "C", "--density", "1500", "--log-json",
              "--set", "store.path=/data/experience",
              "--set", "security.trusted_keys=/keys/public.json", "--set", "security.signing_key=/keys/trainer-C.key"]
    depends_on:
      zenohd-C:
        condition: service_healthy
    volumes:
      - ${DUCF_TOML:-./ducf.toml}:/config/ducf.toml:ro
      - experience-C:/data/experience
      - ${DUCF_KEYS:-./keys}/public.json:/keys/public.json:ro
      - ${DUCF_KEYS:-./keys}/trainer-C.key:/keys/trainer-C.key:ro
    healthcheck: *healthcheck
    networks: [site-C]

  vehicle-C:
    <<: *lean
    environment:
      DUCF_CONNECT: tcp/zenohd-C:7447
      DUCF_CONFIG: /config/ducf.toml
      DUCF_METRICS_PORT: "9464"  # /metrics (common/metrics.py): what the monitoring profile scrapes
      DUCF_METRICS_HOST: 0.0.0.0
    command: ["ducf", "vehicle", "--intersection", "C", "--density", "1500", "--log-json",
              "--set", "security.trusted_keys=/keys/public.json"]
    depends_on:
      zenohd-C:
        condition: service_healthy
    volumes:
      - ${DUCF_TOML:-./ducf.toml}:/config/ducf.toml:ro
      - ${DUCF_KEYS:-./keys}/public.json:/keys/public.json:ro
    healthcheck: *healthcheck
    networks: [site-C]

  # ---- intersection D: 2100 veh/lane/hour: its router, edge trainer and vehicle interactor
  zenohd-D:
    <<: *router
    command: ["-c", "/etc/zenoh/zenohd.json5", "--connect", "tcp/zenohd:7447", "--adminspace-permissions", "none"]
    networks: [site-D, uplink-D]

  trainer-D:
    <<: *trainer
    environment:
      DUCF_CONNECT: tcp/zenohd-D:7447
      DUCF_CONFIG: /config/ducf.toml
      DUCF_METRICS_PORT: "9464"  # /metrics (common/metrics.py): what the monitoring profile scrapes
      DUCF_METRICS_HOST: 0.0.0.0
    command: ["ducf", "trainer", "--intersection", "D", "--density", "2100", "--log-json",
              "--set", "store.path=/data/experience",
              "--set", "security.trusted_keys=/keys/public.json", "--set", "security.signing_key=/keys/trainer-D.key"]
    depends_on:
      zenohd-D:
        condition: service_healthy
    volumes:
      - ${DUCF_TOML:-./ducf.toml}:/config/ducf.toml:ro
      - experience-D:/data/experience
      - ${DUCF_KEYS:-./keys}/public.json:/keys/public.json:ro
      - ${DUCF_KEYS:-./keys}/trainer-D.key:/keys/trainer-D.key:ro
    healthcheck: *healthcheck
    networks: [site-D]

  vehicle-D:
    <<: *lean
    environment:
      DUCF_CONNECT: tcp/zenohd-D:7447
      DUCF_CONFIG: /config/ducf.toml
      DUCF_METRICS_PORT: "9464"  # /metrics (common/metrics.py): what the monitoring profile scrapes
      DUCF_METRICS_HOST: 0.0.0.0
    command: ["ducf", "vehicle", "--intersection", "D", "--density", "2100", "--log-json",
              "--set", "security.trusted_keys=/keys/public.json"]
    depends_on:
      zenohd-D:
        condition: service_healthy
    volumes:
      - ${DUCF_TOML:-./ducf.toml}:/config/ducf.toml:ro
      - ${DUCF_KEYS:-./keys}/public.json:/keys/public.json:ro
    healthcheck: *healthcheck
    networks: [site-D]

  # ---- optional monitoring: `docker compose -f deploy/docker-compose.yml --profile monitoring up -d`
  # Prometheus scrapes every daemon's /metrics (deploy/prometheus.yml). The sites' daemons are on their
  # internal site networks only, so Prometheus joins each of them and the cloud network: it is the one
  # container on both sides (it only scrapes; it routes nothing), and only when this profile is on.
  prometheus:
    image: prom/prometheus:v2.53.0
    profiles: ["monitoring"]
    restart: unless-stopped
    command: ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.retention.time=7d"]
    volumes:
      - ./prometheus.yml:/etc/prometheus/prometheus.yml:ro
    ports:
      - "127.0.0.1:9090:9090"      # the Prometheus UI, from the host only
    healthcheck:
      test: ["CMD", "wget", "-qO-", "http://127.0.0.1:9090/-/ready"]
      interval: 10s
      timeout: 5s
      retries: 3
    networks: [cloud, site-A, site-B, site-C, site-D]

volumes:
  checkpoints:
  experience-A:
  experience-B:
  experience-C:
  experience-D:

# One network per site and one per uplink. A site's vehicle interactor and trainer are on their site
# network only, with the site router, so experience cannot reach the cloud even by mistake: no
# container of the cloud is on it. The site router is also on its uplink network, which the cloud
# router is on too: the one way out of a site. The aggregator is on the cloud network only. Every
# network but the cloud's is internal (no route out of the host); the cloud network carries the
# cloud router's port published on 127.0.0.1. docker-compose.wan.yml puts Toxiproxy on the uplinks.
networks:
  cloud: {}
  site-A: {internal: true}
  uplink-A: {internal: true}
  site-B: {internal: true}
  uplink-B: {internal: true}
  site-C: {internal: true}
  uplink-C: {internal: true}
  site-D: {internal: true}
  uplink-D: {internal: true}
