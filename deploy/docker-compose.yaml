# roadcalib on a single machine: the server and its registry on a named volume.
#
#   docker compose -f deploy/docker-compose.yaml up -d --build
#   docker compose -f deploy/docker-compose.yaml ps          # health: roadcalib health (grpc.health.v1)
#   build/bin/roadcalib sites --server 127.0.0.1:50051
#
# Batch recalibration (`roadcalib batch`, resumable) over deploy/bundles/list.txt:
#   docker compose -f deploy/docker-compose.yaml --profile batch run --rm batch
services:
  roadcalib:
    build:
      context: ..
      dockerfile: Dockerfile
    image: roadcalib:0.1.0
    restart: unless-stopped
    environment:
      ROADCALIB_LISTEN: "0.0.0.0:50051"
      ROADCALIB_REGISTRY: /var/lib/roadcalib
      ROADCALIB_DRAIN_SECONDS: "20"
      ROADCALIB_WORKER_THREADS: "2"
    ports:
      # Loopback only: the server speaks plaintext gRPC. Publish on 0.0.0.0 behind a TLS proxy.
      - "127.0.0.1:50051:50051"
    volumes:
      - registry:/var/lib/roadcalib
    healthcheck:
      # Readiness (the service's own name): NOT_SERVING while the registry's volume is gone, so
      # that the services depending on this one (service_healthy) wait for a usable server.
      test: ["CMD", "roadcalib", "health", "--server", "127.0.0.1:50051", "--timeout_s", "3",
             "--service", "roadcalib.v1.CalibrationService"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
    # Longer than the drain (ROADCALIB_DRAIN_SECONDS) plus the server's 2 s watchdog.
    stop_grace_period: 30s
    user: "10001:10001"
    read_only: true
    tmpfs:
      - /tmp
    cap_drop:
      - ALL
    security_opt:
      - no-new-privileges:true

  batch:
    profiles: ["batch"]
    image: roadcalib:0.1.0
    depends_on:
      roadcalib:
        condition: service_healthy
    entrypoint: ["roadcalib"]
    command: ["batch", "--server", "roadcalib:50051", "--bundles", "/bundles/list.txt",
              "--parallel", "2", "--report", "/tmp/batch-report.json"]
    volumes:
      - ./bundles:/bundles:ro
    user: "10001:10001"
    read_only: true
    tmpfs:
      - /tmp
    cap_drop:
      - ALL
    security_opt:
      - no-new-privileges:true

volumes:
  registry: {}
