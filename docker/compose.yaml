# `docker compose -f docker/compose.yaml up`: the eclipse/zenoh router and one container per service,
# every one authenticated by mutual TLS and held to the router's ACL (docker/zenohd.json5, generated
# by `python -m common.access`). First make the certificates, valid for the router's name:
#   kpam certs docker/certs --host router
# Read from the host through the router's REST plugin, bound to loopback:
#   curl http://127.0.0.1:8000/kpam/simulator/sim0/health
# More risk workers: `docker compose -f docker/compose.yaml up --scale risk-worker=4`.
# (Compose v1 rejects a top-level `name:`, so there is none.)
version: "3.8"

x-service: &service
  image: kpam:latest
  build:
    context: ..
    dockerfile: docker/Dockerfile
  depends_on:
    router:
      condition: service_healthy
  restart: unless-stopped
  init: true
  environment:
    KPAM_TLS: /certs
  volumes:
    - ./certs:/certs:ro
    - runs:/opt/kpam/runs

x-health: &health
  interval: 10s
  timeout: 10s
  retries: 3
  start_period: 60s

services:
  router:
    image: eclipse/zenoh:1.10.2  # the same release as the eclipse-zenoh Python package
    command: ["-c", "/config/zenohd.json5"]
    volumes:
      - ./zenohd.json5:/config/zenohd.json5:ro
      - ./certs:/certs:ro
    ports:
      - "127.0.0.1:7447:7447"  # TLS only, and only from this host; other hosts: publish it on purpose
      - "127.0.0.1:8000:8000"  # REST: loopback only (it is not held to the ACL)
    healthcheck:
      <<: *health
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/@/*/router"]
      start_period: 10s
    restart: unless-stopped
    init: true

  simulator:
    <<: *service
    command: ["simulator", "--connect", "tls/router:7447"]
    healthcheck:
      <<: *health
      test: ["CMD", "kpam", "health", "simulator", "--subject", "simulator", "--connect", "tls/router:7447"]

  planner:
    <<: *service
    command: ["planner", "--connect", "tls/router:7447"]
    healthcheck:
      <<: *health
      test: ["CMD", "kpam", "health", "planner", "--subject", "planner", "--connect", "tls/router:7447"]

  controller:
    <<: *service
    command: ["controller", "--connect", "tls/router:7447"]
    healthcheck:
      <<: *health
      test: ["CMD", "kpam", "health", "controller", "--subject", "controller", "--connect", "tls/router:7447"]

  perception:
    <<: *service
    command: ["perception", "--connect", "tls/router:7447"]
    healthcheck:
      <<: *health
      test: ["CMD", "kpam", "health", "perception", "--subject", "perception", "--connect", "tls/router:7447"]

  risk:
    <<: *service
    command: ["risk", "--connect", "tls/router:7447"]
    healthcheck:
      <<: *health
      test: ["CMD", "kpam", "health", "risk", "--subject", "risk", "--connect", "tls/router:7447"]

  risk-worker:  # scales: each replica names itself after its container
    <<: *service
    entrypoint: ["sh", "-c", "exec kpam risk worker --instance \"w-$$HOSTNAME\" --connect tls/router:7447"]
    healthcheck:
      <<: *health
      test: ["CMD", "sh", "-c", "kpam health risk-worker --instance \"w-$$HOSTNAME\" --subject risk-worker --connect tls/router:7447"]

volumes:
  runs:  # the campaign store, logs and videos outlive the containers
