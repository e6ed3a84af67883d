# The 'formation' fleet, one container per process, written by `formflight compose formation` from the
# scenario: do not edit by hand, run the command again (docs/deploy.md, Containers).
#   podman build -f deploy/Containerfile -t formflight .   (or docker build; tests/test_image.py builds
#   it from Debian packages with no registry)
#   docker compose -f FILE up -d && docker compose -f FILE wait world && docker compose -f FILE down
# The run lands in /runs (the `runs` volume or the folder given with --runs).
name: "formflight-formation"
services:
  certs:
    image: "formflight:latest"
    restart: "no"
    environment:
      PYTHONUNBUFFERED: "1"
    command: ["formflight", "certs", "/certs", "--if-missing", "--agents", "4", "--fleet", "formation", "--san", "router", "--router", "tls/router:7447", "--router-listen", "tls/0.0.0.0:7447"]
    volumes: ["certs:/certs"]
  router:
    image: "formflight:latest"
    command: ["formflight", "router", "--certs", "/certs"]
    restart: "no"
    environment:
      PYTHONUNBUFFERED: "1"
      OPENBLAS_NUM_THREADS: "1"
      OMP_NUM_THREADS: "1"
      MKL_NUM_THREADS: "1"
    depends_on:
      certs:
        condition: "service_completed_successfully"
    volumes: ["certs:/certs:ro"]
    healthcheck:
      test: ["CMD", "formflight", "health", "--tcp", "127.0.0.1:7447"]
      interval: "2s"
      timeout: "15s"
      retries: 30
      start_period: "2s"
    ports: ["7447:7447"]
  world:
    image: "formflight:latest"
    command: ["formflight", "world", "--connect", "tls/router:7447", "--mode", "client", "--zenoh-config", "/certs/zenoh/world.json5", "--scenario", "formation", "--require", "recorder"]
    restart: "no"
    environment:
      PYTHONUNBUFFERED: "1"
      OPENBLAS_NUM_THREADS: "1"
      OMP_NUM_THREADS: "1"
      MKL_NUM_THREADS: "1"
    depends_on:
      certs:
        condition: "service_completed_successfully"
      router:
        condition: "service_healthy"
    volumes: ["certs:/certs:ro"]
    healthcheck:
      test: ["CMD", "formflight", "health", "--connect", "tls/router:7447", "--mode", "client", "--zenoh-config", "/certs/zenoh/world.json5", "--fleet", "formation", "--alive", "world"]
      interval: "2s"
      timeout: "15s"
      retries: 30
      start_period: "2s"
  recorder:
    image: "formflight:latest"
    command: ["formflight", "record", "--connect", "tls/router:7447", "--mode", "client", "--zenoh-config", "/certs/zenoh/recorder.json5", "--fleet", "formation", "--out", "/runs/run.mcap"]
    restart: "no"
    environment:
      PYTHONUNBUFFERED: "1"
      OPENBLAS_NUM_THREADS: "1"
      OMP_NUM_THREADS: "1"
      MKL_NUM_THREADS: "1"
    depends_on:
      certs:
        condition: "service_completed_successfully"
      router:
        condition: "service_healthy"
    volumes: ["runs:/runs", "certs:/certs:ro"]
  agent-1:
    image: "formflight:latest"
    command: ["formflight", "agent", "--connect", "tls/router:7447", "--mode", "client", "--zenoh-config", "/certs/zenoh/agent-1.json5", "--scenario", "formation", "--id", "1"]
    restart: "no"
    environment:
      PYTHONUNBUFFERED: "1"
      OPENBLAS_NUM_THREADS: "1"
      OMP_NUM_THREADS: "1"
      MKL_NUM_THREADS: "1"
    depends_on:
      certs:
        condition: "service_completed_successfully"
      world:
        condition: "service_healthy"
    volumes: ["certs:/certs:ro"]
  agent-2:
    image: "formflight:latest"
    command: ["formflight", "agent", "--connect", "tls/router:7447", "--mode", "client", "--zenoh-config", "/certs/zenoh/agent-2.json5", "--scenario", "formation", "--id", "2"]
    restart: "no"
    environment:
      PYTHONUNBUFFERED: "1"
      OPENBLAS_NUM_THREADS: "1"
      OMP_NUM_THREADS: "1"
      MKL_NUM_THREADS: "1"
    depends_on:
      certs:
        condition: "service_completed_successfully"
      world:
        condition: "service_healthy"
    volumes: ["certs:/certs:ro"]
  agent-3:
    image: "formflight:latest"
    command: ["formflight", "agent", "--connect", "tls/router:7447", "--mode", "client", "--zenoh-config", "/certs/zenoh/agent-3.json5", "--scenario", "formation", "--id", "3"]
    restart: "no"
    environment:
      PYTHONUNBUFFERED: "1"
      OPENBLAS_NUM_THREADS: "1"
      OMP_NUM_THREADS: "1"
      MKL_NUM_THREADS: "1"
    depends_on:
      certs:
        condition: "service_completed_successfully"
      world:
        condition: "service_healthy"
    volumes: ["certs:/certs:ro"]
  agent-4:
    image: "formflight:latest"
    command: ["formflight", "agent", "--connect", "tls/router:7447", "--mode", "client", "--zenoh-config", "/certs/zenoh/agent-4.json5", "--scenario", "formation", "--id", "4"]
    restart: "no"
    environment:
      PYTHONUNBUFFERED: "1"
      OPENBLAS_NUM_THREADS: "1"
      OMP_NUM_THREADS: "1"
      MKL_NUM_THREADS: "1"
    depends_on:
      certs:
        condition: "service_completed_successfully"
      world:
        condition: "service_healthy"
    volumes: ["certs:/certs:ro"]
volumes:
  runs: {}
  certs: {}
