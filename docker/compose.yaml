# `docker compose -f docker/compose.yaml up`: the eclipse/zenoh router and one container per service.
# Read keys from the host through the router's REST plugin, e.g.
#   curl http://localhost:8000/kpam/alive/**
# (Compose v1 rejects a top-level `name:`, so there is none.)
version: "3.8"

x-service: &service
  image: kpam:latest
  build:
    context: ..
    dockerfile: docker/Dockerfile
  depends_on:
    - router
  restart: unless-stopped
  init: true

services:
  router:
    image: eclipse/zenoh:1.10.2  # the same release as the eclipse-zenoh Python package
    command: ["-l", "tcp/0.0.0.0:7447", "--rest-http-port", "8000"]
    ports:
      - "7447:7447"
      - "8000:8000"
    restart: unless-stopped
    init: true

  simulator:
    <<: *service
    command: ["simulator", "--mode", "client", "--connect", "tcp/router:7447"]

  planner:
    <<: *service
    command: ["planner", "--mode", "client", "--connect", "tcp/router:7447"]

  controller:
    <<: *service
    command: ["controller", "--mode", "client", "--connect", "tcp/router:7447"]

  perception:
    <<: *service
    command: ["perception", "--mode", "client", "--connect", "tcp/router:7447"]

  risk:
    <<: *service
    command: ["risk", "--mode", "client", "--connect", "tcp/router:7447"]
