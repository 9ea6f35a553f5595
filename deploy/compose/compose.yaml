# evadrive with Prometheus and Grafana. From the repository root:
#   docker compose -f deploy/compose/compose.yaml up --build
# Grafana's admin password comes from grafana.env (git-ignored), made once from the example:
#   sed "s/^GF_SECURITY_ADMIN_PASSWORD=.*/GF_SECURITY_ADMIN_PASSWORD=$(openssl rand -hex 16)/" \
#     deploy/compose/grafana.env.example > deploy/compose/grafana.env
# Every port is published on 127.0.0.1 only: gRPC 127.0.0.1:50051 (native evadrive.v1.Planner +
# KServe v2), server metrics 127.0.0.1:9090/metrics, Prometheus http://127.0.0.1:9091 (alerts
# under /alerts), Grafana http://127.0.0.1:3000 (login required, no anonymous access),
# dashboard "evadrive". To reach them from elsewhere use an SSH tunnel or a proxy with auth.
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
      - "127.0.0.1:50051:50051"
      - "127.0.0.1:9090:9090"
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
      - "127.0.0.1:9091:9090"   # host 9090 is the server's own metrics port
    depends_on:
      - server
    restart: unless-stopped

  grafana:
    image: grafana/grafana:11.6.0
    # GF_SECURITY_ADMIN_USER / GF_SECURITY_ADMIN_PASSWORD (see the top of this file). Without the
    # file Compose refuses to start. Grafana applies them when it creates its database, i.e. on
    # the first start with an empty grafana-data volume (see deploy/README.md to change it later).
    # GRAFANA_ENV_FILE points elsewhere (e.g. outside the checkout); relative to deploy/compose/.
    env_file:
      - ${GRAFANA_ENV_FILE:-./grafana.env}
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "false"
      GF_USERS_ALLOW_SIGN_UP: "false"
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
      - "127.0.0.1:3000:3000"
    depends_on:
      - prometheus
    restart: unless-stopped

volumes:
  prometheus-data: {}
  grafana-data: {}
