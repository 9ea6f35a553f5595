# Prometheus for the Compose stack (deploy/compose/compose.yaml). Check with
#   promtool check config deploy/compose/prometheus.yml
global:
  scrape_interval: 15s
  evaluation_interval: 15s

# deploy/prometheus/alerts.yml is mounted at /etc/prometheus/rules/evadrive-alerts.yml.
# No Alertmanager in this stack: firing alerts show at http://localhost:9091/alerts.
rule_files:
  - rules/*.yml

scrape_configs:
  - job_name: evadrive
    metrics_path: /metrics
    scrape_interval: 5s
    static_configs:
      - targets: ["server:9090"]
        labels:
          service: evadrive-server
  - job_name: prometheus
    static_configs:
      - targets: ["localhost:9090"]
