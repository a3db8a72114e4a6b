# A coordinator (with its embedded router) and N worker containers on one private network,
# over mutual TLS + user/password + access control: deploy/bus/router.toml for the
# coordinator, deploy/bus/worker.toml for the workers, the certificates made once by
#   deploy/container/make-compose-certs.sh                  (into deploy/container/certs)
# and handed to each container as secrets (its own key only; ca.key is never mounted).
# Change the passwords first (deploy/bus/users.txt, router.toml, worker.toml). Then
#   docker compose -f deploy/container/compose.yaml up --build --scale worker=4
#   podman-compose -f deploy/container/compose.yaml up --build --scale worker=4   (or podman compose)
# The front lands in ./runs/compose/front.json. The coordinator listens on every interface
# of its container (tls/0.0.0.0:7447): without TLS crystalbox would refuse that endpoint.
name: crystalbox

services:
  coordinator:
    build:
      context: ../..
      dockerfile: deploy/container/Containerfile
    image: crystalbox:latest
    # Listen on the container's interfaces; wait for 4 workers (or go on after 60 s).
    command: ["--bus-config", "/etc/crystalbox/router.toml", "-v", "run", "examples/sync.toml",
              "--listen", "tls/0.0.0.0:7447", "--no-workers", "--workers", "4", "--out", "/runs/compose"]
    working_dir: /opt/crystalbox
    volumes:
      - ../../runs:/runs
      - ../bus/router.toml:/etc/crystalbox/router.toml:ro
    secrets:
      - source: users
        target: /etc/crystalbox/users.txt
      - source: ca
        target: /etc/crystalbox/certs/ca.pem
      - source: coordinator-certificate
        target: /etc/crystalbox/certs/coordinator.pem
      - source: coordinator-key
        target: /etc/crystalbox/certs/coordinator.key

  worker:
    image: crystalbox:latest
    depends_on: [coordinator]
    # One worker process per container, its id one the user "worker" owns ("worker.<container
    # hostname>": the access rules let that user serve worker.* only). Workers wait for the
    # router and retry; the coordinator's certificate names DNS:coordinator, which they check.
    entrypoint: ["sh", "-c", "exec crystalbox --bus-config /etc/crystalbox/worker.toml -v worker --connect tls/coordinator:7447 --procs 1 --worker-id \"worker.$$(hostname)\""]
    stop_signal: SIGTERM
    volumes:
      - ../bus/worker.toml:/etc/crystalbox/worker.toml:ro
    secrets:
      - source: ca
        target: /etc/crystalbox/certs/ca.pem
      - source: worker-certificate
        target: /etc/crystalbox/certs/worker.pem
      - source: worker-key
        target: /etc/crystalbox/certs/worker.key

# Paths relative to this file; make-compose-certs.sh writes certs/.
secrets:
  users:
    file: ../bus/users.txt
  ca:
    file: certs/ca.pem
  coordinator-certificate:
    file: certs/coordinator.pem
  coordinator-key:
    file: certs/coordinator.key
  worker-certificate:
    file: certs/worker.pem
  worker-key:
    file: certs/worker.key
