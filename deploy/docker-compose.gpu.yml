# GPUs for the learner, on a host with NVIDIA's driver and container
# toolkit: the learner's container gets the GPUs by device request, and
# every experiment trains on them (`serve --devices`, whatever the
# experiment file's `devices` says). One GPU is cuda:0; list more in both
# places for data parallelism (count: 2 and --devices=cuda:0,cuda:1).
#
#   docker-compose -p cusgail -f deploy/docker-compose.yml -f deploy/docker-compose.gpu.yml up -d --scale actor=4
version: "2.4"

services:
  learner:
    command:
      - cusgail-learner
      - serve
      - --replay=http://replay:50051
      - --listen=0.0.0.0:50052
      - --token-file=/run/secrets/token
      - --out=/data/experiments
      - --experiment=/etc/cusgail/experiment.toml
      - --devices=cuda:0
    environment:
      NVIDIA_VISIBLE_DEVICES: all
      NVIDIA_DRIVER_CAPABILITIES: compute,utility
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
