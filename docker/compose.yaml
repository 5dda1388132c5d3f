# The atlas-cueing stack on one host (docs/deploy.md): a zenoh router on 127.0.0.1:7447
# and every stage a service connecting to it; the API on 127.0.0.1:8000. Loopback only,
# plain TCP, like a local `atlas-cueing run`: a zenoh client on the host with the default
# config (`atlas-cueing echo 'atlas/atlas1/**'`) reaches it. Across hosts: compose.tls.yaml.
#   make docker && make docker-up     (make docker-down to stop)
# Each stage also listens on a free loopback port: zenoh peers (the default config's mode)
# link to each other directly, told by the router's gossip; a zenoh 1.x router does not
# forward between two peers that have no link of their own.
# Valid for docker-compose v1 (Debian's 1.29) and compose v2.
x-stage: &stage
  image: ${ATLAS_IMAGE:-local/atlas-cueing:latest}
  network_mode: host
  restart: unless-stopped
  volumes:
    - state:/var/lib/atlas-cueing
    - config:/etc/atlas-cueing
  depends_on:
    router:
      condition: service_healthy

services:
  router:
    image: ${ATLAS_IMAGE:-local/atlas-cueing:latest}
    network_mode: host
    restart: unless-stopped
    command: ["router", "--config", "/etc/atlas-cueing/platform.yaml", "--listen", "tcp/127.0.0.1:7447"]
    volumes:
      - config:/etc/atlas-cueing
    healthcheck:
      test: ["CMD", "python3", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 3).close()"]
      interval: 5s
      timeout: 4s
      retries: 5
      start_period: 30s

  kinematics:
    <<: *stage
    # the control path's threads at SCHED_RR (stages.realtime_priority) and nice -10; without
    # the capability the stage says so once and runs at normal priority
    cap_add: [SYS_NICE]
    command: ["serve", "kinematics", "--config", "/etc/atlas-cueing/platform.yaml",
              "--state-dir", "/var/lib/atlas-cueing", "--zenoh-listen", "tcp/127.0.0.1:0"]
    healthcheck: &status-check
      # the stage's own status message, heard through the router
      test: ["CMD-SHELL", "atlas-cueing echo \"atlas/*/status/$$ATLAS_STAGE\" --count 1 --timeout 10 >/dev/null"]
      interval: 30s
      timeout: 25s
      retries: 3
      start_period: 90s
    environment:
      ATLAS_STAGE: kinematics

  cueing:
    <<: *stage
    # the control path's threads at SCHED_RR (stages.realtime_priority) and nice -10; without
    # the capability the stage says so once and runs at normal priority
    cap_add: [SYS_NICE]
    command: ["serve", "cueing", "--config", "/etc/atlas-cueing/platform.yaml",
              "--state-dir", "/var/lib/atlas-cueing", "--zenoh-listen", "tcp/127.0.0.1:0"]
    healthcheck: *status-check
    environment:
      ATLAS_STAGE: cueing

  source:
    <<: *stage
    command: ["serve", "source", "--config", "/etc/atlas-cueing/platform.yaml",
              "--state-dir", "/var/lib/atlas-cueing", "--zenoh-listen", "tcp/127.0.0.1:0"]
    healthcheck: *status-check
    environment:
      ATLAS_STAGE: source

  api:
    <<: *stage
    # the image's healthcheck: GET http://127.0.0.1:8000/healthz
    command: ["serve", "api", "--config", "/etc/atlas-cueing/platform.yaml",
              "--state-dir", "/var/lib/atlas-cueing", "--zenoh-listen", "tcp/127.0.0.1:0"]

volumes:
  state:
  config:
