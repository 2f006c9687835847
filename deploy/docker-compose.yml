# The cpl local cluster on one host: a learner, two actors beside it over
# shared memory (iceoryx2), and two over gRPC through the compose network.
#
#   deploy/build-images.sh                      # the image, from local content
#   docker-compose -f deploy/docker-compose.yml up
#   cpl-learner stats --addr http://localhost:50051
#
# Written for docker-compose 1.29 and `docker compose` v2 alike (file format
# 2.4, which both read). Settings from the environment:
#   CPL_IMAGE       image to run (cpl:local, what build-images.sh tags)
#   CPL_CONFIG      the training config (./k8s/cluster.toml, which Kubernetes mounts too)
#   CPL_TOKEN_FILE  the actors' token (./secrets/token, which build-images.sh makes)
#   CPL_GRPC_PORT   the host port of the learner's gRPC (50051)
#   CPL_SHM_SIZE    the shared-memory volume's size (512m)
#   CPL_CONTEXT     the build context build-images.sh filled (./context)
# See deploy/README.md for why shared memory is a tmpfs volume rather than
# `ipc: shareable`.
version: "2.4"

x-cpl: &cpl
  image: ${CPL_IMAGE:-cpl:local}
  # tini as pid 1: signals reach the binary, and a crash is a crash.
  init: true
  stop_signal: SIGTERM
  # A crash leaves no core file in the run folder.
  ulimits:
    core: 0
  environment:
    RUST_LOG: ${RUST_LOG:-info}

services:
  learner:
    <<: *cpl
    build:
      context: ${CPL_CONTEXT:-./context}
    command:
      - cpl-learner
      - serve
      - --config=/etc/cpl/config.toml
      - --out=/var/lib/cpl/run
      - --resume
      - --grpc=0.0.0.0:50051
      - --shm=cpl
      - --token-file=/run/secrets/cpl-token
    # A finished curriculum exits 0 and stays down; a crash comes back and
    # resumes from the checkpoint and the replay log.
    restart: on-failure
    # Room for the final checkpoint after SIGTERM.
    stop_grace_period: 60s
    ports:
      - "${CPL_GRPC_PORT:-50051}:50051"
    volumes:
      - run:/var/lib/cpl
      - shm:/dev/shm
      - iceoryx2:/tmp/iceoryx2
      - ${CPL_CONFIG:-./k8s/cluster.toml}:/etc/cpl/config.toml:ro
      - ${CPL_TOKEN_FILE:-./secrets/token}:/run/secrets/cpl-token:ro
    healthcheck:
      test: [CMD, cpl-learner, health, --addr=http://127.0.0.1:50051]
      interval: 5s
      timeout: 5s
      retries: 3
      start_period: 120s

  shm-actor:
    <<: *cpl
    command: [cpl-actor, run, --shm=cpl, --envs=1]
    restart: always
    scale: 2
    volumes:
      - shm:/dev/shm
      - iceoryx2:/tmp/iceoryx2
    depends_on:
      learner:
        condition: service_healthy

  grpc-actor:
    <<: *cpl
    command: [cpl-actor, run, --learner=http://learner:50051, --token-file=/run/secrets/cpl-token, --envs=1]
    restart: always
    scale: 2
    volumes:
      - ${CPL_TOKEN_FILE:-./secrets/token}:/run/secrets/cpl-token:ro
    depends_on:
      learner:
        condition: service_healthy

volumes:
  # The run folder: checkpoints, replay snapshot, replay log, curve.
  run: {}
  # Shared by the learner and the shm actors, and outliving a restart of
  # either: a restarted learner's segments appear to the running actors.
  shm:
    driver_opts: {type: tmpfs, device: tmpfs, o: "size=${CPL_SHM_SIZE:-512m},mode=1777"}
  iceoryx2:
    driver_opts: {type: tmpfs, device: tmpfs, o: "size=16m,mode=1777"}
