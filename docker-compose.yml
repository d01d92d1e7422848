# scanrig scale-out: one API, N job workers, Redis, one shared data volume.
#
#   export SCANRIG_TOKENS='{"alice": "a-long-random-secret"}'
#   docker compose up -d --build                 # 2 workers
#   docker compose up -d --scale worker=6        # more workers on this host
#
# The API (bound to 0.0.0.0 in its container, so bearer tokens are required) runs no workers of
# its own; it sweeps the job table for jobs of dead workers and re-queues them. Workers share
# the data volume (artefacts + SQLite job table in WAL mode: same host only) and the Redis queue.
name: scanrig

x-scanrig: &scanrig
  build: .
  image: scanrig:latest
  restart: unless-stopped
  volumes:
    - data:/data
  environment: &env
    SCANRIG_DATA_DIR: /data
    SCANRIG_REDIS_URL: redis://redis:6379/0
    SCANRIG_TOKENS: ${SCANRIG_TOKENS:?set SCANRIG_TOKENS to a JSON object of client name -> token}
  depends_on:
    redis:
      condition: service_healthy

services:
  redis:
    image: redis:7-bookworm
    command: ["redis-server", "--appendonly", "yes", "--save", "60", "1"]
    restart: unless-stopped
    volumes:
      - redis:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10

  api:
    <<: *scanrig
    command: ["python", "-m", "api.server", "--host", "0.0.0.0", "--port", "8000", "--workers", "0"]
    ports:
      - "${SCANRIG_PORT:-8000}:8000"
    # An all-simulated rig unless configured. For a real one add
    #   environment: SCANRIG_RIG_CONFIG: /config/rig.toml
    #   volumes: ["./rig.toml:/config/rig.toml:ro", "data:/data"]
    #   devices: ["/dev/ttyUSB0", "/dev/video0", "/dev/fb0"]

  worker:
    <<: *scanrig
    command: ["python", "-m", "api.queue", "--workers", "${SCANRIG_WORKER_THREADS:-1}"]
    healthcheck:
      disable: true
    stop_grace_period: 120s
    deploy:
      replicas: ${SCANRIG_WORKER_REPLICAS:-2}

volumes:
  data:
  redis:
