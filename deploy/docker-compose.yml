# One host: the expert data job, replay, the learner and the actors (scale
# them with `--scale actor=N` for gRPC, `--scale actor-shm=N` for shared
# memory), built by deploy/build.sh. Inside the compose
# network the services listen on all interfaces so that the others reach
# them; on the host, replay and the learner's Control are published on
# loopback only. Every RPC, health checks included, needs the bearer token
# in deploy/token, mounted as a secret file.
#
# The learner starts deploy/ps-gail.toml itself (or the experiment file that
# CUSGAIL_EXPERIMENT names), and resumes it from its
# newest checkpoint whenever it (re)starts.
#
#   deploy/build.sh && docker-compose -p cusgail -f deploy/docker-compose.yml up -d --scale actor=1 --scale actor-shm=1
#   cusgail exp --learner http://127.0.0.1:50052 --token-file deploy/token status ps-gail
version: "2.4"

volumes:
  data:
  # iceoryx2's node and service files, shared by replay and the shm actors
  # (its shared memory itself is the IPC namespace they share).
  iceoryx2:

x-token: &token ./token:/run/secrets/token:ro

services:
  expert-data:
    image: cusgail:local
    volumes: [data:/data, ./expert-data.sh:/usr/local/bin/expert-data.sh:ro]
    command: [expert-data.sh]

  # Holds the IPC and PID namespaces that replay and the shm actors share.
  # Replay cannot hold them itself: a restarted replay container gets new
  # namespaces, and actors that had joined the old ones would never reach it.
  namespaces:
    image: cusgail:local
    ipc: shareable
    # The shared /dev/shm holds iceoryx2's segments, about 40 MB per shm
    # actor: Docker's default of 64 MB holds one (a second dies of SIGBUS).
    shm_size: 1gb
    command: [sh, -c, 'trap "exit 0" TERM; sleep infinity & wait']
    restart: unless-stopped

  replay:
    image: cusgail:local
    depends_on:
      expert-data:
        condition: service_completed_successfully
      namespaces:
        condition: service_started
    volumes: [data:/data, *token, ./replay.toml:/etc/cusgail/replay.toml:ro, iceoryx2:/tmp/iceoryx2]
    # Its shared memory is actor-shm's: the same IPC and PID namespaces.
    ipc: service:namespaces
    pid: service:namespaces
    ports: ["127.0.0.1:50051:50051"]
    command: [cusgail-replay, --config=/etc/cusgail/replay.toml, --listen=0.0.0.0:50051, --token-file=/run/secrets/token]
    healthcheck:
      test: [CMD, cusgail, health, "http://127.0.0.1:50051", --token-file=/run/secrets/token]
      interval: 10s
      timeout: 6s
      retries: 3
      start_period: 60s
    # It writes a final checkpoint on SIGTERM (up to 60 s).
    stop_grace_period: 70s
    restart: unless-stopped

  learner:
    image: cusgail-learner:local
    depends_on:
      replay:
        condition: service_healthy
    volumes: [data:/data, *token, "${CUSGAIL_EXPERIMENT:-./ps-gail.toml}:/etc/cusgail/experiment.toml:ro"]
    ports: ["127.0.0.1:50052:50052"]
    command:
      - cusgail-learner
      - serve
      - --replay=http://replay:50051
      - --listen=0.0.0.0:50052
      - --token-file=/run/secrets/token
      - --out=/data/experiments
      - --experiment=/etc/cusgail/experiment.toml
    healthcheck:
      test: [CMD, cusgail, health, "http://127.0.0.1:50052", --token-file=/run/secrets/token]
      interval: 10s
      timeout: 6s
      retries: 3
      start_period: 30s
    # The iteration in flight and a checkpoint on SIGTERM (up to 60 s).
    stop_grace_period: 70s
    restart: unless-stopped

  actor:
    image: cusgail:local
    depends_on:
      learner:
        condition: service_healthy
    volumes: [data:/data, *token]
    # Each replica takes its actor id (its samples' and episodes' id) from
    # its container's hostname, so `--scale actor=N` needs no numbering.
    command:
      - sh
      - -c
      - >-
        exec cusgail-actor run --learner http://learner:50052 --replay http://replay:50051 --transport grpc
        --data /data/merge-expert.mcap --data /data/interchange-expert.mcap --sims 4 --history-frames 4 --token-file /run/secrets/token
        --actor-id $$(( $$(cksum < /etc/hostname | cut -d ' ' -f 1) % 16777216 ))
    stop_grace_period: 15s
    restart: unless-stopped

  # Actors on replay's host that send their samples through iceoryx2 shared
  # memory (`--scale actor-shm=N`): replay's IPC and PID namespaces, and
  # iceoryx2's files, are theirs too. They still take the weights from the
  # learner by gRPC.
  actor-shm:
    image: cusgail:local
    depends_on:
      learner:
        condition: service_healthy
    ipc: service:namespaces
    pid: service:namespaces
    volumes: [data:/data, *token, iceoryx2:/tmp/iceoryx2]
    command:
      - sh
      - -c
      - >-
        exec cusgail-actor run --learner http://learner:50052 --transport shm --shm-service cusgail-compose
        --data /data/merge-expert.mcap --data /data/interchange-expert.mcap --sims 4 --history-frames 4 --token-file /run/secrets/token
        --actor-id $$(( $$(cksum < /etc/hostname | cut -d ' ' -f 1) % 16777216 ))
    stop_grace_period: 15s
    restart: unless-stopped
