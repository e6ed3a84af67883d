# One fleet, one container per process, on one Docker host (docs/deploy.md has the plain commands for
# several machines). Build the image from the repository root, then start the fleet:
#   docker build -f deploy/Containerfile -t formflight .
#   docker compose -f deploy/compose.yaml up --abort-on-container-exit world
# The run lands in the `runs` volume (run.mcap); `docker compose ... run --rm recorder formflight report /runs`
# draws it. Every process is a Zenoh client of the router (deploy/zenoh/client.json5): a star through
# `router:7447`. With netem (a scenario with [netem]): `docker compose --profile netem ... up`.
# Secure profile (mutual TLS + access control): see docs/deploy.md, "Secure fleet".

x-formflight: &formflight
  image: formflight:latest
  build:
    context: ..
    dockerfile: deploy/Containerfile
  depends_on: [router]
  restart: "no"
  environment:
    PYTHONUNBUFFERED: "1"

services:
  router:
    <<: *formflight
    depends_on: []
    command: ["formflight", "router", "--listen", "tcp/0.0.0.0:7447",
              "--zenoh-config", "/app/deploy/zenoh/router.json5"]
    ports: ["7447:7447"]

  world:
    <<: *formflight
    command: ["formflight", "world", "--scenario", "/app/deploy/scenarios/formation.toml",
              "--connect", "tcp/router:7447", "--mode", "client", "--zenoh-config", "/app/deploy/zenoh/client.json5",
              "--require", "recorder"]

  recorder:
    <<: *formflight
    command: ["formflight", "record", "--fleet", "formation", "--out", "/runs/run.mcap",
              "--connect", "tcp/router:7447", "--mode", "client", "--zenoh-config", "/app/deploy/zenoh/client.json5"]
    volumes: ["runs:/runs"]

  netem:
    <<: *formflight
    profiles: [netem]
    command: ["formflight", "netem", "--scenario", "/app/deploy/scenarios/formation.toml",
              "--connect", "tcp/router:7447", "--mode", "client", "--zenoh-config", "/app/deploy/zenoh/client.json5"]

  agent-1:
    <<: *formflight
    command: ["formflight", "agent", "--scenario", "/app/deploy/scenarios/formation.toml", "--id", "1",
              "--connect", "tcp/router:7447", "--mode", "client", "--zenoh-config", "/app/deploy/zenoh/client.json5"]

  agent-2:
    <<: *formflight
    command: ["formflight", "agent", "--scenario", "/app/deploy/scenarios/formation.toml", "--id", "2",
              "--connect", "tcp/router:7447", "--mode", "client", "--zenoh-config", "/app/deploy/zenoh/client.json5"]

  agent-3:
    <<: *formflight
    command: ["formflight", "agent", "--scenario", "/app/deploy/scenarios/formation.toml", "--id", "3",
              "--connect", "tcp/router:7447", "--mode", "client", "--zenoh-config", "/app/deploy/zenoh/client.json5"]

  agent-4:
    <<: *formflight
    command: ["formflight", "agent", "--scenario", "/app/deploy/scenarios/formation.toml", "--id", "4",
              "--connect", "tcp/router:7447", "--mode", "client", "--zenoh-config", "/app/deploy/zenoh/client.json5"]

volumes:
  runs: {}
