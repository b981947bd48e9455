# A WAN that can misbehave, as an override of deploy/docker-compose.yml: Toxiproxy (service `wan`)
# sits on every uplink network and on the cloud network, and each site router reaches the cloud
# router only through it, over its own proxy (deploy/toxiproxy.json: uplink-X listens on 1744N and
# forwards to zenohd:7447). The cloud router leaves the uplink networks, so a site has no other way
# out. With no toxic the proxies forward bytes unchanged; latency, bandwidth caps and partitions are
# set per uplink through Toxiproxy's HTTP API (port 8474 on the `wan` container, not published:
# reach it from a container on the cloud network or, on Linux, from the host at the container's
# address). deploy/wan.py drives it; `python benchmarks/bench_wan.py` runs the scenarios.
#
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.wan.yml up -d --build --wait
#   python -m deploy.wan --project ducf latency D 100 --jitter 10   # +100 ms each way on site D's uplink
#   python -m deploy.wan --project ducf cut D                       # partition site D from the cloud
#   python -m deploy.wan --project ducf heal D                      # and heal it
#   python -m deploy.wan --project ducf clear                       # remove every toxic

services:
  wan:
    image: ghcr.io/shopify/toxiproxy:2.11.0
    restart: unless-stopped
    command: ["-host", "0.0.0.0", "-config", "/etc/toxiproxy.json"]
    volumes:
      - ./toxiproxy.json:/etc/toxiproxy.json:ro
    networks: [cloud, uplink-A, uplink-B, uplink-C, uplink-D]
    depends_on:
      zenohd:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "/toxiproxy-cli", "list"]
      interval: 5s
      timeout: 5s
      retries: 3
      start_period: 5s

  zenohd:
    networks: !override [cloud]

  zenohd-A:
    command: ["-c", "/etc/zenoh/zenohd.json5", "--connect", "tcp/wan:17441", "--adminspace-permissions", "none"]
    depends_on: {wan: {condition: service_healthy}}
  zenohd-B:
    command: ["-c", "/etc/zenoh/zenohd.json5", "--connect", "tcp/wan:17442", "--adminspace-permissions", "none"]
    depends_on: {wan: {condition: service_healthy}}
  zenohd-C:
    command: ["-c", "/etc/zenoh/zenohd.json5", "--connect", "tcp/wan:17443", "--adminspace-permissions", "none"]
    depends_on: {wan: {condition: service_healthy}}
  zenohd-D:
    command: ["-c", "/etc/zenoh/zenohd.json5", "--connect", "tcp/wan:17444", "--adminspace-permissions", "none"]
    depends_on: {wan: {condition: service_healthy}}
