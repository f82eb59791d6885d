# The deployment of docs/deploy.md: a Zenoh router enforcing the access control, two replicas of the
# safety service behind it (one leads and decides, the other stands by), the MAVLink bridge in front
# of a simulated vehicle. Configuration is mounted from docker/config/ on the host.
#   docker compose -f docker/compose.yaml up --build
name: rta

x-service: &service
  build: { context: .., dockerfile: docker/Dockerfile }
  image: rta-service:local
  depends_on: [router]
  restart: unless-stopped
  volumes:
    - ./config:/etc/rta:ro

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    ports:
      - "7447:7447"          # Zenoh: every client of the service (credentials required, see users.txt)
    volumes:
      - ./config/router.json5:/etc/zenoh/router.json5:ro
      - ./config/users.txt:/etc/zenoh/users.txt:ro
    restart: unless-stopped

  rta-service-1:
    <<: *service
    command: ["serve", "--config", "/etc/rta/service.toml", "--zenoh-config", "/etc/rta/zenoh-service-1.json5"]
    healthcheck:
      test: ["CMD", "rta-service", "health", "--zenoh-mode", "client", "--connect", "tcp/router:7447",
             "--zenoh-config", "/etc/rta/zenoh-health.json5", "--zid", "a1", "--timeout", "5"]
      interval: 10s
      timeout: 20s
      start_period: 90s
      retries: 3

  rta-service-2:
    <<: *service
    command: ["serve", "--config", "/etc/rta/service.toml", "--zenoh-config", "/etc/rta/zenoh-service-2.json5"]
    healthcheck:
      test: ["CMD", "rta-service", "health", "--zenoh-mode", "client", "--connect", "tcp/router:7447",
             "--zenoh-config", "/etc/rta/zenoh-health.json5", "--zid", "a2", "--timeout", "5"]
      interval: 10s
      timeout: 20s
      start_period: 90s
      retries: 3

  bridge:
    build: { context: .., dockerfile: docker/Dockerfile.bridge }
    image: rta-mavlink-bridge:local
    command: ["--offboard", "udpin:0.0.0.0:14541", "--autopilot", "udpin:0.0.0.0:14540", "--agent", "uav1",
              "--service-config", "/etc/rta/service.toml", "--zenoh-mode", "client", "--connect", "tcp/router:7447",
              "--zenoh-config", "/etc/rta/zenoh-bridge.json5"]
    ports:
      - "14541:14541/udp"    # MAVLink: the offboard controller (QGroundControl, MAVSDK) connects here
    volumes:
      - ./config:/etc/rta:ro
    depends_on:
      rta-service-1: { condition: service_healthy }
      rta-service-2: { condition: service_healthy }
    restart: unless-stopped

  vehicle:
    image: rta-mavlink-bridge:local
    entrypoint: ["rta-service"]
    command: ["sim-vehicle", "--endpoint", "udpout:bridge:14540", "--start-airborne", "10"]
    depends_on: [bridge]
    restart: unless-stopped
