# One host: the expert data set and the replay service (the learner and the
# actors join when they land). Inside the compose network replay listens on
# all interfaces so other containers reach it; on the host it is published
# on loopback only. Every RPC needs the bearer token in deploy/token.
#
#   deploy/build.sh && docker-compose -p cusgail -f deploy/docker-compose.yml up -d
version: "2.4"

volumes:
  data:

services:
  expert-data:
    image: cusgail:local
    volumes: [data:/data]
    command: ["sh", "-c", "test -s /data/merge-expert.mcap || cusgail data generate --scenario merge --minutes 10 --seed 1 --out /data/merge-expert.mcap"]

  replay:
    image: cusgail:local
    depends_on:
      expert-data:
        condition: service_completed_successfully
    volumes:
      - data:/data
      - ./token:/run/secrets/token:ro
    ports: ["127.0.0.1:50051:50051"]
    command:
      - cusgail-replay
      - --listen=0.0.0.0:50051
      - --token-file=/run/secrets/token
      - --expert=/data/merge-expert.mcap
      - --checkpoint-dir=/data/replay
    restart: unless-stopped
