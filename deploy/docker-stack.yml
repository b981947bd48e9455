# DUCF on Docker Swarm, the multi-machine engine: the services of docker-compose.yml (a cloud router and the
# aggregator; per site A–D a router, an edge trainer and a vehicle interactor), placed by node label so
# that on several machines each site's services run on that site's node and the cloud's on the cloud
# node. Networks are overlays: one per site and one per uplink (internal), and the cloud's, exactly as
# in docker-compose.yml, so a site's experience never leaves its node; only the site router's uplink
# crosses to the cloud node. deploy/README.md ("Several machines: Docker Swarm") gives the recipe;
# tests/integration/test_swarm.py runs it on a one-node swarm that carries every label.
#
#   docker swarm init --advertise-addr <cloud node address>     # on the cloud node; `join` on each site node
#   docker node update --label-add ducf.cloud=true <cloud node>
#   docker node update --label-add ducf.site-A=true <site A node>   # … B, C, D
#   docker compose -f deploy/docker-compose.yml build           # on every node (or push to a registry)
#   ducf keys init deploy/keys                                  # once, on the node that deploys
#   docker stack deploy -c deploy/docker-stack.yml ducf
#
# What differs from docker-compose.yml, and why:
# - Placement: `deploy.placement.constraints` on node labels (ducf.cloud, ducf.site-X).
# - Files: the TOML, the router config and the public key set are swarm configs, each service's signing
#   key a swarm secret (docker keeps both in the swarm's raft store and hands them only to the tasks
#   that name them), mounted at the paths docker-compose.yml bind-mounts, so the commands are the same.
# - State: named volumes are local to the node a task runs on: a trainer's experience stays on its
#   site's node, the aggregator's checkpoints on the cloud node (placement keeps each task there).
# - Nothing is published: swarm publishes on every address of every node. Reach the federation from a
#   container on the attachable cloud network, e.g.
#   docker run --rm --network ducf_cloud ducf-lean:local ducf status --connect tcp/zenohd:7447
# - Names: every service is endpoint_mode dnsrr (see x-restart below).
# - Restarts: deploy.restart_policy (docker-compose.yml's `restart: unless-stopped`); depends_on does
#   not exist in swarm: every daemon waits for its router and retries.
version: "3.8"

x-lean: &lean
  image: ducf-lean:local
  init: true
  stop_grace_period: 30s
  healthcheck: &healthcheck
    test: ["CMD", "ducf", "health"]
    interval: 5s
    timeout: 10s
    retries: 3
    start_period: 240s
  environment: &env-cloud
    DUCF_CONNECT: tcp/zenohd:7447
    DUCF_CONFIG: /config/ducf.toml

x-router: &router
  image: eclipse/zenoh:1.10.2
  environment:
    RUST_LOG: info
  configs:
    - {source: zenohd_json5, target: /etc/zenoh/zenohd.json5}
  healthcheck:
    test: ["CMD-SHELL", "nc -z 127.0.0.1 7447"]
    interval: 5s
    timeout: 5s
    retries: 3
    start_period: 5s

# endpoint_mode dnsrr: a service's name resolves to its task's address. Swarm's default (a virtual IP
# balanced by the kernel's IPVS) is of no use to one-replica services and does not work where the
# kernel has no IPVS (these machines: a connection to a VIP gets "no route to host").
x-restart: &restart
  restart_policy: {condition: any, delay: 2s}
  endpoint_mode: dnsrr

services:
  # ---- the cloud node
  zenohd:
    <<: *router
    command: ["-c", "/etc/zenoh/zenohd.json5", "--adminspace-permissions", "none"]
    networks: [cloud, uplink-A, uplink-B, uplink-C, uplink-D]
    deploy:
      <<: *restart
      placement: {constraints: [node.labels.ducf.cloud == true]}

  aggregator:
    <<: *lean
    command: ["ducf", "aggregator", "--log-json",
              "--set", "federation.checkpoint_dir=/data/checkpoints",
              "--set", "federation.expected_trainers=4", "--set", "federation.linger=true",
              "--set", "security.trusted_keys=/keys/public.json", "--set", "security.signing_key=/keys/aggregator.key"]
    configs:
      - {source: ducf_toml, target: /config/ducf.toml}
      - {source: public_keys, target: /keys/public.json}
    secrets:
      - {source: aggregator_key, target: /keys/aggregator.key}
    volumes: [checkpoints:/data/checkpoints]
    networks: [cloud]
    deploy:
      <<: *restart
      placement: {constraints: [node.labels.ducf.cloud == true]}

  # ---- site A's node: 300 veh/lane/hour
  zenohd-A:
    <<: *router
    command: ["-c", "/etc/zenoh/zenohd.json5", "--connect", "tcp/zenohd:7447", "--adminspace-permissions", "none"]
    networks: [site-A, uplink-A]
    deploy:
      <<: *restart
      placement: {constraints: [node.labels.ducf.site-A == true]}

  trainer-A:
    <<: *lean
    image: ducf-trainer:local
    environment: {DUCF_CONNECT: "tcp/zenohd-A:7447", DUCF_CONFIG: /config/ducf.toml}
    command: ["ducf", "trainer", "--intersection", "A", "--density", "300", "--log-json",
              "--set", "store.path=/data/experience",
              "--set", "security.trusted_keys=/keys/public.json", "--set", "security.signing_key=/keys/trainer-A.key"]
    configs:
      - {source: ducf_toml, target: /config/ducf.toml}
      - {source: public_keys, target: /keys/public.json}
    secrets:
      - {source: trainer-A_key, target: /keys/trainer-A.key}
    volumes: [experience-A:/data/experience]
    networks: [site-A]
    deploy:
      <<: *restart
      placement: {constraints: [node.labels.ducf.site-A == true]}

  vehicle-A:
    <<: *lean
    environment: {DUCF_CONNECT: "tcp/zenohd-A:7447", DUCF_CONFIG: /config/ducf.toml}
    command: ["ducf", "vehicle", "--intersection", "A", "--density", "300", "--log-json",
              "--set", "security.trusted_keys=/keys/public.json"]
    configs:
      - {source: ducf_toml, target: /config/ducf.toml}
      - {source: public_keys, target: /keys/public.json}
    networks: [site-A]
    deploy:
      <<: *restart
      placement: {constraints: [node.labels.ducf.site-A == true]}

  # ---- site B's node: 900 veh/lane/hour
  zenohd-B:
    <<: *router
    command: ["-c", "/etc/zenoh/zenohd.json5", "--connect", "tcp/zenohd:7447", "--adminspace-permissions", "none"]
    networks: [site-B, uplink-B]
    deploy:
      <<: *restart
      placement: {constraints: [node.labels.ducf.site-B == true]}

  trainer-B:
    <<: *lean
    image: ducf-trainer:local
    environment: {DUCF_CONNECT: "tcp/zenohd-B:7447", DUCF_CONFIG: /config/ducf.toml}
    command: ["ducf", "trainer", "--intersection", "B", "--density", "900", "--log-json",
              "--set", "store.path=/data/experience",
              "--set", "security.trusted_keys=/keys/public.json", "--set", "security.signing_key=/keys/trainer-B.key"]
    configs:
      - {source: ducf_toml, target: /config/ducf.toml}
      - {source: public_keys, target: /keys/public.json}
    secrets:
      - {source: trainer-B_key, target: /keys/trainer-B.key}
    volumes: [experience-B:/data/experience]
    networks: [site-B]
    deploy:
      <<: *restart
      placement: {constraints: [node.labels.ducf.site-B == true]}

  vehicle-B:
    <<: *lean
    environment: {DUCF_CONNECT: "tcp/zenohd-B:7447", DUCF_CONFIG: /config/ducf.toml}
    command: ["ducf", "vehicle", "--intersection", "B", "--density", "900", "--log-json",
              "--set", "security.trusted_keys=/keys/public.json"]
    configs:
      - {source: ducf_toml, target: /config/ducf.toml}
      - {source: public_keys, target: /keys/public.json}
    networks: [site-B]
    deploy:
      <<: *restart
      placement: {constraints: [node.labels.ducf.site-B == true]}

  # ---- site C's node: 1500 veh/lane/hour
  zenohd-C:
    <<: *router
    command: ["-c", "/etc/zenoh/zenohd.json5", "--connect", "tcp/zenohd:7447", "--adminspace-permissions", "none"]
    networks: [site-C, uplink-C]
    deploy:
      <<: *restart
      placement: {constraints: [node.labels.ducf.site-C == true]}

  trainer-C:
    <<: *lean
    image: ducf-trainer:local
    environment: {DUCF_CONNECT: "tcp/zenohd-C:7447", DUCF_CONFIG: /config/ducf.toml}
    command: ["ducf", "trainer", "--intersection", "C", "--density", "1500", "--log-json",
              "--set", "store.path=/data/experience",
              "--set", "security.trusted_keys=/keys/public.json", "--set", "security.signing_key=/keys/trainer-C.key"]
    configs:
      - {source: ducf_toml, target: /config/ducf.toml}
      - {source: public_keys, target: /keys/public.json}
    secrets:
      - {source: trainer-C_key, target: /keys/trainer-C.key}
    volumes: [experience-C:/data/experience]
    networks: [site-C]
    deploy:
      <<: *restart
      placement: {constraints: [node.labels.ducf.site-C == true]}

  vehicle-C:
    <<: *lean
    environment: {DUCF_CONNECT: "tcp/zenohd-C:7447", DUCF_CONFIG: /config/ducf.toml}
    command: ["ducf", "vehicle", "--intersection", "C", "--density", "1500", "--log-json",
              "--set", "security.trusted_keys=/keys/public.json"]
    configs:
      - {source: ducf_toml, target: /config/ducf.toml}
      - {source: public_keys, target: /keys/public.json}
    networks: [site-C]
    deploy:
      <<: *restart
      placement: {constraints: [node.labels.ducf.site-C == true]}

  # ---- site D's node: 2100 veh/lane/hour
  zenohd-D:
    <<: *router
    command: ["-c", "/etc/zenoh/zenohd.json5", "--connect", "tcp/zenohd:7447", "--adminspace-permissions", "none"]
    networks: [site-D, uplink-D]
    deploy:
      <<: *restart
      placement: {constraints: [node.labels.ducf.site-D == true]}

  trainer-D:
    <<: *lean
    image: ducf-trainer:local
    environment: {DUCF_CONNECT: "tcp/zenohd-D:7447", DUCF_CONFIG: /config/ducf.toml}
    command: ["ducf", "trainer", "--intersection", "D", "--density", "2100", "--log-json",
              "--set", "store.path=/data/experience",
              "--set", "security.trusted_keys=/keys/public.json", "--set", "security.signing_key=/keys/trainer-D.key"]
    configs:
      - {source: ducf_toml, target: /config/ducf.toml}
      - {source: public_keys, target: /keys/public.json}
    secrets:
      - {source: trainer-D_key, target: /keys/trainer-D.key}
    volumes: [experience-D:/data/experience]
    networks: [site-D]
    deploy:
      <<: *restart
      placement: {constraints: [node.labels.ducf.site-D == true]}

  vehicle-D:
    <<: *lean
    environment: {DUCF_CONNECT: "tcp/zenohd-D:7447", DUCF_CONFIG: /config/ducf.toml}
    command: ["ducf", "vehicle", "--intersection", "D", "--density", "2100", "--log-json",
              "--set", "security.trusted_keys=/keys/public.json"]
    configs:
      - {source: ducf_toml, target: /config/ducf.toml}
      - {source: public_keys, target: /keys/public.json}
    networks: [site-D]
    deploy:
      <<: *restart
      placement: {constraints: [node.labels.ducf.site-D == true]}

networks:
  cloud: {driver: overlay, attachable: true}
  site-A: {driver: overlay, internal: true}
  uplink-A: {driver: overlay, internal: true}
  site-B: {driver: overlay, internal: true}
  uplink-B: {driver: overlay, internal: true}
  site-C: {driver: overlay, internal: true}
  uplink-C: {driver: overlay, internal: true}
  site-D: {driver: overlay, internal: true}
  uplink-D: {driver: overlay, internal: true}

configs:
  ducf_toml:
    file: "${DUCF_TOML:-./ducf.toml}"
  zenohd_json5: {file: ./zenohd.json5}
  public_keys:
    file: "${DUCF_KEYS:-./keys}/public.json"

secrets:
  aggregator_key:
    file: "${DUCF_KEYS:-./keys}/aggregator.key"
  trainer-A_key:
    file: "${DUCF_KEYS:-./keys}/trainer-A.key"
  trainer-B_key:
    file: "${DUCF_KEYS:-./keys}/trainer-B.key"
  trainer-C_key:
    file: "${DUCF_KEYS:-./keys}/trainer-C.key"
  trainer-D_key:
    file: "${DUCF_KEYS:-./keys}/trainer-D.key"

volumes:
  checkpoints:
  experience-A:
  experience-B:
  experience-C:
  experience-D:
