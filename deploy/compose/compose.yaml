# evadrive with Prometheus and Grafana. From the repository root:
#   docker compose -f deploy/compose/compose.yaml up --build
# gRPC :50051 (native evadrive.v1.Planner + KServe v2), server metrics :9090/metrics,
# Prometheus http://localhost:9091 (alerts under /alerts), Grafana http://localhost:3000
# (anonymous viewer; admin/admin, or GRAFANA_ADMIN_PASSWORD), dashboard "evadrive".
name: evadrive

services:
  server:
    build:
      context: ../..
      dockerfile: deploy/Dockerfile
      target: runtime
    image: evadrive-server:0.1.0
    environment:
      EVADRIVE_ADDR: 0.0.0.0:50051
      EVADRIVE_METRICS_ADDR: 0.0.0.0:9090
      EVADRIVE_LOG_JSON: "true"
      EVADRIVE_MAX_BATCH: "32"
      EVADRIVE_MAX_QUEUE: "256"
      EVADRIVE_MAX_QUEUE_DELAY_US: "2000"
      # The embedded default model is served. For the paper model (mounted below) uncomment:
      # EVADRIVE_MODEL: /models/paper
    volumes:
      - type: bind
        source: ../../models/paper
        target: /models/paper
        read_only: true
    ports:
      - "50051:50051"
      - "9090:9090"
    # The drain: health NOT_SERVING, admitted requests finish, exit 0 (see deploy/README.md).
    stop_grace_period: 30s
    restart: unless-stopped

  prometheus:
    image: prom/prometheus:v3.5.0
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=7d
      - --web.enable-lifecycle
    volumes:
      - type: bind
        source: ./prometheus.yml
        target: /etc/prometheus/prometheus.yml
        read_only: true
      - type: bind
        source: ../prometheus/alerts.yml
        target: /etc/prometheus/rules/evadrive-alerts.yml
        read_only: true
      - prometheus-data:/prometheus
    ports:
      - "9091:9090"   # host 9090 is the server's own metrics port
    depends_on:
      - server
    restart: unless-stopped

  grafana:
    image: grafana/grafana:11.6.0
    environment:
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:-admin}
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/evadrive.json
    volumes:
      - type: bind
        source: ./grafana/provisioning
        target: /etc/grafana/provisioning
        read_only: true
      - type: bind
        source: ./grafana/dashboards
        target: /var/lib/grafana/dashboards
        read_only: true
      - grafana-data:/var/lib/grafana
    ports:
      - "3000:3000"
    depends_on:
      - prometheus
    restart: unless-stopped

volumes:
  prometheus-data: {}
  grafana-data: {}
