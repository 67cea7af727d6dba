# The secured layout in containers (deploy/README.md, "Compose"): one router, every service a
# client of it with its own identity. Profiles split it over the two hosts:
#
#   edge host:  docker compose -f deploy/compose.yaml --profile edge up -d      (router, sim, controller, gateway)
#   GPU host:   COMPVLA_ROUTER=tcp/EDGE_HOST:7447 docker compose -f deploy/compose.yaml --profile gpu up -d
#   one host:   docker compose -f deploy/compose.yaml --profile edge --profile gpu up -d
#
# Before the first start: deploy/zenoh/make-passwords.sh deploy/secrets (the router's dictionary,
# one password per identity, the gateway's REST token), then let the containers' user read them:
# sudo chown -R 10001 deploy/secrets. The images build from the repository (deploy/Dockerfile).
# The controller drives the sim here; for the real FR3 see the note at the controller.

x-service: &service
  image: compvla:edge
  build: { context: .., dockerfile: deploy/Dockerfile, args: { EXTRAS: "edge,sim,gateway" } }
  restart: on-failure
  # The services stop cleanly on SIGINT and SIGTERM; the FR3 backend ramps its torque down first.
  stop_signal: SIGINT
  stop_grace_period: 30s

x-client-env: &client-env
  # A client that keeps retrying until the router answers (a service may start before it).
  COMPVLA_ZENOH_CONFIG: /opt/compvla/deploy/zenoh/client-gpu.json5
  COMPVLA_ZENOH_CONNECT: ${COMPVLA_ROUTER:-tcp/router:7447}
  COMPVLA_ROBOT: ${COMPVLA_ROBOT:-fr3}
  PYTHONUNBUFFERED: "1"

services:
  router:
    <<: *service
    profiles: [edge]
    command: ["compvla-router", "--config", "/opt/compvla/deploy/zenoh/router-secure.json5"]
    ports: ["7447:7447"]
    volumes:
      - ./secrets/users.txt:/etc/compvla/zenoh/users.txt:ro

  sim:
    <<: *service
    profiles: [edge]
    command: ["compvla-sim", "--task", "erase", "--clock", "realtime"]
    environment:
      <<: *client-env
      MUJOCO_GL: egl
      COMPVLA_ZENOH_USER: sim
      COMPVLA_ZENOH_PASSWORD_FILE: /run/secrets/sim_password
    secrets: [sim_password]
    depends_on: [router]

  controller:
    <<: *service
    profiles: [edge]
    # The real robot: ["compvla-controller", "--backend", "fr3", "--robot-ip", "172.16.0.2", "--clock", "realtime"]
    # with network_mode: host (libfranka's UDP), cap_add: [SYS_NICE] and ulimits rtprio: 99, memlock: -1.
    command: ["compvla-controller", "--backend", "sim", "--clock", "realtime"]
    environment:
      <<: *client-env
      COMPVLA_ZENOH_USER: controller
      COMPVLA_ZENOH_PASSWORD_FILE: /run/secrets/controller_password
    secrets: [controller_password]
    depends_on: [router, sim]

  gateway:
    <<: *service
    profiles: [edge]
    command: ["compvla-gateway", "--host", "0.0.0.0", "--token-file", "/run/secrets/gateway_token"]
    ports: ["8080:8080"]
    environment:
      <<: *client-env
      COMPVLA_ZENOH_USER: gateway
      COMPVLA_ZENOH_PASSWORD_FILE: /run/secrets/gateway_password
    secrets: [gateway_password, gateway_token]
    depends_on: [router]

  policy:
    <<: *service
    image: compvla:gpu
    build: { context: .., dockerfile: deploy/Dockerfile, args: { EXTRAS: "all" } }
    profiles: [gpu]
    # A trained model: add "--policy", "compvla:/checkpoints/last" and mount the checkpoint at /checkpoints.
    command: ["compvla-policy", "serve", "--policy", "scripted"]
    environment:
      <<: *client-env
      COMPVLA_ZENOH_USER: policy
      COMPVLA_ZENOH_PASSWORD_FILE: /run/secrets/policy_password
    secrets: [policy_password]
    deploy:
      resources:
        reservations:
          devices: [{ driver: nvidia, count: 1, capabilities: [gpu] }]

  recorder:
    <<: *service
    image: compvla:gpu
    build: { context: .., dockerfile: deploy/Dockerfile, args: { EXTRAS: "all" } }
    profiles: [gpu]
    command: ["compvla-recorder", "record", "--out", "/var/lib/compvla/episodes"]
    environment:
      <<: *client-env
      COMPVLA_ZENOH_USER: recorder
      COMPVLA_ZENOH_PASSWORD_FILE: /run/secrets/recorder_password
    secrets: [recorder_password]
    volumes:
      - ./episodes:/var/lib/compvla/episodes

secrets:
  sim_password: { file: ./secrets/sim.password }
  controller_password: { file: ./secrets/controller.password }
  gateway_password: { file: ./secrets/gateway.password }
  gateway_token: { file: ./secrets/gateway.token }
  policy_password: { file: ./secrets/policy.password }
  recorder_password: { file: ./secrets/recorder.password }
