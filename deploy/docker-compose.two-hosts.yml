# docker-compose.yml laid out as two hosts, over TLS: replay and the learner
# on a `core` network of their own (with the data job and their volumes),
# the actors on an `edge` network that reaches those two only through their
# gRPC ports — no shared memory, no volume in common: the actors make their
# own copy of the (deterministic) expert data. Every connection is TLS
# with the certificate deploy/build.sh makes (`cusgail tls make-ca` into
# deploy/tls, valid for replay, learner, localhost and 127.0.0.1), and the
# bearer token still rides inside.
#
#   deploy/build.sh && docker-compose -p cusgail -f deploy/docker-compose.yml -f deploy/docker-compose.two-hosts.yml up -d --scale actor=2 --scale actor-shm=0
#   cusgail exp --learner https://127.0.0.1:50052 --tls-ca deploy/tls/ca.pem --token-file deploy/token status ps-gail
version: "2.4"

networks:
  core:
  edge:

volumes:
  edge-data:

# The server certificate, its key and the CA certificate; never the CA's key.
x-server-cert: &server-cert ./tls/server.pem:/run/secrets/tls/server.pem:ro
x-server-key: &server-key ./tls/server-key.pem:/run/secrets/tls/server-key.pem:ro
x-ca: &ca ./tls/ca.pem:/run/secrets/tls/ca.pem:ro

services:
  expert-data:
    networks: [core]

  namespaces:
    networks: [core]

  replay:
    networks: [core, edge]
    volumes: [*server-cert, *server-key, *ca]
    command:
      - cusgail-replay
      - --config=/etc/cusgail/replay.toml
      - --listen=0.0.0.0:50051
      - --token-file=/run/secrets/token
      - --tls-cert=/run/secrets/tls/server.pem
      - --tls-key=/run/secrets/tls/server-key.pem
    healthcheck:
      test: [CMD, cusgail, health, "https://127.0.0.1:50051", --tls-ca=/run/secrets/tls/ca.pem, --token-file=/run/secrets/token]

  learner:
    networks: [core, edge]
    volumes: [*server-cert, *server-key, *ca]
    command:
      - cusgail-learner
      - serve
      - --replay=https://replay:50051
      - --tls-ca=/run/secrets/tls/ca.pem
      - --listen=0.0.0.0:50052
      - --tls-cert=/run/secrets/tls/server.pem
      - --tls-key=/run/secrets/tls/server-key.pem
      - --token-file=/run/secrets/token
      - --out=/data/experiments
      - --experiment=/etc/cusgail/experiment.toml
    healthcheck:
      test: [CMD, cusgail, health, "https://127.0.0.1:50052", --tls-ca=/run/secrets/tls/ca.pem, --token-file=/run/secrets/token]

  actor:
    networks: [edge]
    volumes: [edge-data:/data, ./expert-data.sh:/usr/local/bin/expert-data.sh:ro, *ca]
    command:
      - sh
      - -c
      - >-
        expert-data.sh > /dev/null &&
        exec cusgail-actor run --learner https://learner:50052 --replay https://replay:50051 --tls-ca /run/secrets/tls/ca.pem
        --transport grpc --data /data/merge-expert.mcap --data /data/interchange-expert.mcap --sims 4 --history-frames 4
        --token-file /run/secrets/token --actor-id $$(( $$(cksum < /etc/hostname | cut -d ' ' -f 1) % 16777216 ))

  # Shared memory cannot cross hosts: scale it to 0 (`--scale actor-shm=0`).
  actor-shm:
    networks: [core]
