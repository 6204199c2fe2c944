# fairgne on one host: the dual coordinator, the learner and N actors, one container each.
#
#   deploy/offline-image.sh                          # no registry: build the image locally
#   docker compose -f deploy/docker-compose.yml up   # train configs/fair-gne-tau-0.85.toml
#
# With a registry, `up` builds the image from deploy/Dockerfile when it is missing
# (`up --build` rebuilds it). Settings, from the environment or a .env file:
#   FAIRGNE_ACTORS   number of actor containers                         [2]
#                    (or `up --scale actor=N`, also on a running stack)
#   FAIRGNE_REMOTE_ACTORS  with `--profile remote`: actors over gRPC, in   [2]
#                    their own IPC namespace (as on another host)
#   FAIRGNE_MAX_ACTORS most actors at once, sizes the iceoryx2 services   [16]
#   FAIRGNE_SHM_PREFIX iceoryx2 service-name prefix of learner and actors [fairgne]
#   FAIRGNE_CONFIG   training config: absolute, or ./-relative to deploy/ [./configs/fair-gne-tau-0.85.toml]
#   FAIRGNE_RUN      run folder name inside the `runs` volume           [default]
#   FAIRGNE_IMAGE    image                                              [fairgne:latest]
#   FAIRGNE_SHM_SIZE size of the shared /dev/shm                        [512m]
#   RUST_LOG         log filter of every service                        [info]
# Nothing is published to the host. The metrics endpoints are opt-in:
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.metrics.yml up
# `down` keeps the named volumes (the run folder, the coordinator's λ and version);
# `down -v` removes them.
#
# What crosses which boundary: actors → coordinator (episode summaries) and coordinator →
# actors, learner (λ) are gRPC over the compose network, by service name. Transitions
# (actors → learner) and policy weights (learner → actors) are iceoryx2 shared memory: the
# files iceoryx2 maps live in /dev/shm and its service/node files in /tmp/iceoryx2, so the
# learner and every actor share one /dev/shm (`ipc: service:shm`), one /tmp/iceoryx2
# (volume `iceoryx2`) and one uid (the image's 10001). A private /dev/shm fails silently:
# the peers simply never see each other.
#
# Why a separate `shm` service owns the IPC namespace rather than the learner: Docker gives
# an `ipc: shareable` container a *fresh* /dev/shm each time it restarts, while containers
# that joined it keep the old one. With the learner as the owner, one learner restart
# (restart: on-failure) would split it from every actor until they were restarted too. The
# owner here is `sleep`, which has no reason to fail; the learner and actors can restart
# freely and always rejoin the same /dev/shm.

# The project name (volumes fairgne_runs, ...) comes from deploy/.env: a top-level `name:`
# would be clearer but docker-compose 1.x, still the one many distributions ship, refuses it.

x-service: &service
  image: ${FAIRGNE_IMAGE:-fairgne:latest}
  # On every service, not only one: docker-compose 1.x would otherwise try to *pull* the
  # image for the first service it creates. Once one service has built it, the others find
  # it present.
  build:
    context: ..
    dockerfile: deploy/Dockerfile
    args:
      RUST_IMAGE: ${RUST_IMAGE:-rust:1.95-slim-bookworm}
      RUNTIME_IMAGE: ${RUNTIME_IMAGE:-debian:bookworm-slim}
  # tini as PID 1: forwards SIGTERM to the service and reaps children.
  init: true
  restart: on-failure
  read_only: true
  tmpfs:
    - /tmp
  cap_drop:
    - ALL
  security_opt:
    - no-new-privileges:true
  environment:
    RUST_LOG: ${RUST_LOG:-info}
    # Plain log lines in `docker compose logs` (tracing's ANSI colours otherwise).
    NO_COLOR: "1"

# Short syntax: compose resolves a ./-relative source against this folder (the long syntax
# leaves it relative in docker-compose 1.x, which the engine then refuses).
x-config: &config ${FAIRGNE_CONFIG:-./configs/fair-gne-tau-0.85.toml}:/etc/fairgne/config.toml:ro

x-iceoryx2: &iceoryx2
  type: volume
  source: iceoryx2
  target: /tmp/iceoryx2

services:
  # Owns the IPC namespace and /dev/shm the learner and the actors share (see above).
  shm:
    <<: *service
    ipc: shareable
    shm_size: ${FAIRGNE_SHM_SIZE:-512m}
    command: ["sleep", "infinity"]
    # Holding the volume keeps its tmpfs mounted for exactly as long as /dev/shm lives.
    volumes:
      - *iceoryx2

  dual-coordinator:
    <<: *service
    # The training config's [dual] table (τ, η, λ_max, ...) and [run] kkt_epsilon become
    # the coordinator's settings, so the one mounted file decides for every service.
    command:
      - fairgne-coordinator-from-config
      - /etc/fairgne/config.toml
      # 0.0.0.0 rather than the binary's 127.0.0.1 default, on purpose: the learner and the
      # actors are other containers and reach it as dual-coordinator:50051. The port is not
      # published, so only this project's network can reach it.
      - --listen=0.0.0.0:50051
      # Plaintext on the project's private network (nothing is published); across hosts give
      # it TLS (--tls-cert, --tls-key; README "Actors on other hosts").
      - --insecure
      - --state-dir=/var/lib/fairgne/coordinator
      - --metrics-addr=0.0.0.0:9100
    volumes:
      - *config
      - coordinator-state:/var/lib/fairgne/coordinator
    healthcheck:
      # A gRPC health check (grpc.health.v1) of the coordinator's service, not a TCP probe:
      # it reports NOT_SERVING while draining on SIGTERM.
      test: ["CMD", "fairgne-healthcheck", "grpc", "127.0.0.1:50051", "fairgne.v1.DualCoordinator"]
      interval: 5s
      timeout: 5s
      retries: 3
      start_period: 10s

  learner:
    <<: *service
    ipc: "service:shm"
    depends_on:
      shm:
        condition: service_started
      dual-coordinator:
        condition: service_healthy
    command:
      - fairgne-learner
      - --config=/etc/fairgne/config.toml
      - --run-dir=/var/lib/fairgne/runs/${FAIRGNE_RUN:-default}
      - --coordinator=http://dual-coordinator:50051
      # 0.0.0.0 for the same reason as the coordinator's address; not published by default.
      - --metrics-addr=0.0.0.0:9101
      # Sizes the iceoryx2 services; the actors pass the same (they must match).
      - --max-actors=${FAIRGNE_MAX_ACTORS:-16}
      # The iceoryx2 service names; the actors pass the same.
      - --shm-prefix=${FAIRGNE_SHM_PREFIX:-fairgne}
      # A restart (restart: on-failure) runs this same command: continue from the last
      # checkpoint in the run folder, or start fresh when there is none.
      - --resume
      # The network transport for the `remote` profile's actors. Plaintext (--insecure) on
      # the project's private network, not published; across hosts give it TLS
      # (--grpc-tls-cert/--grpc-tls-key, README "Actors on other hosts").
      - --grpc-addr=0.0.0.0:9300
      - --insecure
    volumes:
      - *config
      - runs:/var/lib/fairgne/runs
      - *iceoryx2
    # Time to write the final checkpoint on SIGTERM.
    stop_grace_period: 60s
    healthcheck:
      test: ["CMD", "fairgne-healthcheck", "http", "http://127.0.0.1:9101/metrics"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s

  actor:
    <<: *service
    ipc: "service:shm"
    deploy:
      replicas: ${FAIRGNE_ACTORS:-2}
    depends_on:
      shm:
        condition: service_started
      dual-coordinator:
        condition: service_healthy
      # Started, not healthy: actors must wait for the learner's weights anyway (a
      # restarted learner goes away and comes back under them).
      learner:
        condition: service_started
    # Every replica runs this one command, so each derives its actor id (a u32) from its
    # hostname: the container id, distinct per container and kept across its restarts.
    command:
      - bash
      - -c
      - >-
        exec fairgne-actor
        --actor-id="$$((16#$${HOSTNAME:0:8}))"
        --config=/etc/fairgne/config.toml
        --coordinator=http://dual-coordinator:50051
        --max-actors=${FAIRGNE_MAX_ACTORS:-16}
        --shm-prefix=${FAIRGNE_SHM_PREFIX:-fairgne}
    volumes:
      - *config
      - *iceoryx2

  # `--profile remote` (or COMPOSE_PROFILES=remote): actors in their own IPC namespace, no
  # shared /dev/shm, reaching the learner by service name over gRPC, as actors on another
  # host would.
  remote-actor:
    <<: *service
    profiles: ["remote"]
    ipc: private
    deploy:
      replicas: ${FAIRGNE_REMOTE_ACTORS:-2}
    depends_on:
      dual-coordinator:
        condition: service_healthy
      learner:
        condition: service_started
    command:
      - bash
      - -c
      - >-
        exec fairgne-actor
        --actor-id="$$((16#$${HOSTNAME:0:8}))"
        --config=/etc/fairgne/config.toml
        --coordinator=http://dual-coordinator:50051
        --transport=grpc
        --learner=http://learner:9300
    volumes:
      - *config

volumes:
  runs:
  coordinator-state:
  # iceoryx2's node and service files must vanish together with /dev/shm (after a `down`,
  # stale files would describe segments that no longer exist), so this volume is a tmpfs:
  # docker mounts it while any container uses it (`shm` always does), and it starts empty
  # on the next `up`.
  iceoryx2:
    driver: local
    driver_opts:
      type: tmpfs
      device: tmpfs
      o: "size=64m,uid=10001,gid=10001,mode=0700"
