# A coordinator (with its embedded router) and N worker containers on one private network.
#   docker compose -f deploy/container/compose.yaml up --build --scale worker=4
#   podman-compose -f deploy/container/compose.yaml up --build --scale worker=4   (or podman compose)
# The front lands in ./runs/compose/front.json. The compose network is private, so the
# router's "without TLS" warning is expected; for TLS mount deploy/bus and the
# certificates and set CRYSTALBOX_BUS_CONFIG (commented lines below).
name: crystalbox

services:
  coordinator:
    build:
      context: ../..
      dockerfile: deploy/container/Containerfile
    image: crystalbox:latest
    # Listen on the container's interfaces; wait for 4 workers (or go on after 60 s).
    command: ["-v", "run", "examples/sync.toml", "--listen", "tcp/0.0.0.0:7447", "--no-workers",
              "--workers", "4", "--out", "/runs/compose"]
    working_dir: /opt/crystalbox
    volumes:
      - ../../runs:/runs
    #  - ../bus:/etc/crystalbox:ro
    #environment:
    #  CRYSTALBOX_BUS_CONFIG: /etc/crystalbox/router.toml   # then listen on tls/0.0.0.0:7447

  worker:
    image: crystalbox:latest
    depends_on: [coordinator]
    # Workers wait for the router and retry; they stop with the coordinator's network gone.
    command: ["-v", "worker", "--connect", "tcp/coordinator:7447", "--procs", "1"]
    stop_signal: SIGTERM
    #volumes:
    #  - ../bus:/etc/crystalbox:ro
    #environment:
    #  CRYSTALBOX_BUS_CONFIG: /etc/crystalbox/worker.toml   # then connect to tls/coordinator:7447
