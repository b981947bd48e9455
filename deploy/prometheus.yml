# Prometheus' scrape config for the compose deployment's `monitoring` profile
# (docker compose -f deploy/docker-compose.yml --profile monitoring up -d): every DUCF daemon serves
# /metrics on port 9464 inside its network (DUCF_METRICS_PORT, common/metrics.py). The routers are not
# scraped: zenohd's admin space is closed (--adminspace-permissions none) and exposes no Prometheus text.
# Prometheus is the one service on the cloud network and on every site network: the sites' daemons are
# reachable on their internal site network only (see docker-compose.yml, "networks").
global:
  scrape_interval: 15s
  scrape_timeout: 5s

scrape_configs:
  - job_name: aggregator
    static_configs:
      - targets: ["aggregator:9464"]
        labels: {site: cloud}
  - job_name: trainer
    static_configs:
      - targets: ["trainer-A:9464"]
        labels: {site: A}
      - targets: ["trainer-B:9464"]
        labels: {site: B}
      - targets: ["trainer-C:9464"]
        labels: {site: C}
      - targets: ["trainer-D:9464"]
        labels: {site: D}
  - job_name: vehicle
    static_configs:
      - targets: ["vehicle-A:9464"]
        labels: {site: A}
      - targets: ["vehicle-B:9464"]
        labels: {site: B}
      - targets: ["vehicle-C:9464"]
        labels: {site: C}
      - targets: ["vehicle-D:9464"]
        labels: {site: D}
