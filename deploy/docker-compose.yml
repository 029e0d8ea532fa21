# The whole bunny bus on one Docker host: the official Zenoh router and one container per
# service. Simulation by default (MuJoCo robot, no glove boards, the simulated Vision Pro with
# `--profile sim`). See deploy/README.md for hardware, two hosts and the secure variant.
#
#   docker compose -f deploy/docker-compose.yml --profile sim up -d --build
#   docker compose -f deploy/docker-compose.yml ps          # health from the liveliness tokens
#   docker compose -f deploy/docker-compose.yml down        # SIGTERM: robot-driver e-stops first
name: bunny

x-bunny: &bunny
  image: bunny-teleop:0.1.0
  build: { context: .., dockerfile: deploy/Dockerfile }
  init: true                      # reaps the compiler children of arm-control's first start
  restart: unless-stopped
  stop_signal: SIGTERM
  stop_grace_period: 10s          # services exit within 2 s; robot-driver e-stops on the way
  depends_on: [router]            # services also retry joining until the router answers
  volumes:
    - ./zenoh:/etc/bunny/zenoh:ro
  environment: &bunny-env
    BUNNY_BUS__CONNECT: "[tcp/router:7447]"
    ZENOH_CONFIG: /etc/bunny/zenoh/client.json5
    BUNNY_LOG_FORMAT: json

# The control path runs real-time (SCHED_RR at BUNNY_SCHEDULING__PRIORITY, bunny_services.tools.up.REALTIME;
# deploy/README.md): the service sets it itself at start, which needs this capability and limit.
# On a host without spare cores set BUNNY_SCHEDULING__POLICY to normal, or the rest starves.
x-realtime: &realtime
  cap_add: [SYS_NICE]
  ulimits:
    rtprio: 30

services:
  router:
    image: eclipse/zenoh:1.10.2   # = the eclipse-zenoh wheel (pyproject.toml); checked by tests
    restart: unless-stopped
    init: true
    stop_grace_period: 10s
    # Plain TCP, no authentication: it listens inside the compose network (the containers reach
    # it as router:7447) and the host publishes the port on its loopback alone. Two hosts: the
    # secure variant (docker-compose.secure.yml), which publishes it on the lab network over TLS.
    command: ["-c", "/etc/zenoh/router.json5", "--listen", "tcp/0.0.0.0:7447"]
    volumes:
      - ./zenoh/router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "127.0.0.1:7447:7447/tcp"  # this host's own tools (bunny monitor, bunny estop)
    healthcheck:                  # the REST admin space (plugins.rest in router.json5)
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/@/*/router"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 5s

  robot-driver:
    <<: [*bunny, *realtime]
    command: ["robot-driver"]
    environment:
      <<: *bunny-env
      BUNNY_SCHEDULING__POLICY: rr
      BUNNY_SCHEDULING__PRIORITY: "30"
      BUNNY_BACKEND: ${BUNNY_ROBOT_BACKEND:-mujoco}    # hardware: the xArm7s + Ability hands
      BUNNY_SIM__VIEWER: "false"
      BUNNY_XARM__IP__LEFT: ${BUNNY_XARM_LEFT_IP:-192.168.1.208}
      BUNNY_XARM__IP__RIGHT: ${BUNNY_XARM_RIGHT_IP:-192.168.1.206}
      BUNNY_HAND__PORT__LEFT: /dev/bunny-hand-left
      BUNNY_HAND__PORT__RIGHT: /dev/bunny-hand-right
    devices:                      # the Ability hands' serial adapters (unused in simulation)
      - ${BUNNY_HAND_LEFT_DEV:-/dev/null}:/dev/bunny-hand-left
      - ${BUNNY_HAND_RIGHT_DEV:-/dev/null}:/dev/bunny-hand-right
    healthcheck: &health
      test: ["CMD", "bunny", "monitor", "--set", "duration_s=3", "--set", "expect=[robot-driver]",
             "--set", "instance=healthcheck-robot-driver", "--log-level", "warning"]
      interval: 15s
      timeout: 10s
      retries: 3
      start_period: 30s

  haptics-driver:
    <<: [*bunny, *realtime]
    command: ["haptics-driver"]
    environment:
      <<: *bunny-env
      BUNNY_SCHEDULING__POLICY: rr
      BUNNY_SCHEDULING__PRIORITY: "15"
      # null: no glove board, commands are only published; set the *_PORT variables to
      # /dev/bunny-glove-left|right and the *_DEV ones to the Arduinos' devices on the host.
      BUNNY_BOARDS__LEFT__PORT: ${BUNNY_GLOVE_LEFT_PORT:-null}
      BUNNY_BOARDS__RIGHT__PORT: ${BUNNY_GLOVE_RIGHT_PORT:-null}
      BUNNY_CALIBRATION__DIRECTORY: /var/lib/bunny/haptics-calibration
    devices:
      - ${BUNNY_GLOVE_LEFT_DEV:-/dev/null}:/dev/bunny-glove-left
      - ${BUNNY_GLOVE_RIGHT_DEV:-/dev/null}:/dev/bunny-glove-right
    volumes:
      - ./zenoh:/etc/bunny/zenoh:ro
      - haptics-calibration:/var/lib/bunny/haptics-calibration
    healthcheck:
      <<: *health
      test: ["CMD", "bunny", "monitor", "--set", "duration_s=3", "--set", "expect=[haptics-driver]",
             "--set", "instance=healthcheck-haptics-driver", "--log-level", "warning"]

  pose-bridge:
    <<: [*bunny, *realtime]
    command: ["pose-bridge"]
    environment:
      <<: *bunny-env
      BUNNY_SCHEDULING__POLICY: rr
      BUNNY_SCHEDULING__PRIORITY: "20"
      BUNNY_HOST: ${VISIONPRO_HOST:-visionpro-sim}    # the Vision Pro's address (the app shows it)
    healthcheck:
      <<: *health
      test: ["CMD", "bunny", "monitor", "--set", "duration_s=3", "--set", "expect=[pose-bridge]",
             "--set", "instance=healthcheck-pose-bridge", "--log-level", "warning"]

  visionpro-sim:                  # the simulated headset: `--profile sim`
    <<: *bunny
    profiles: [sim]
    depends_on: []
    command: ["visionpro-sim", "--set", "host=0.0.0.0", "--set", "script=handover", "--set", "loop=true"]
    healthcheck:                  # not a bus member: its gRPC port accepts connections
      <<: *health
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 12345), 2).close()"]
      start_period: 10s

  hand-retarget:
    <<: [*bunny, *realtime]
    command: ["hand-retarget"]
    environment:
      <<: *bunny-env
      BUNNY_SCHEDULING__POLICY: rr
      BUNNY_SCHEDULING__PRIORITY: "20"
    healthcheck:
      <<: *health
      test: ["CMD", "bunny", "monitor", "--set", "duration_s=3", "--set", "expect=[hand-retarget]",
             "--set", "instance=healthcheck-hand-retarget", "--log-level", "warning"]

  arm-control:
    <<: [*bunny, *realtime]
    command: ["arm-control"]
    environment:
      <<: *bunny-env
      BUNNY_SCHEDULING__POLICY: rr
      BUNNY_SCHEDULING__PRIORITY: "20"
    volumes:
      - ./zenoh:/etc/bunny/zenoh:ro
      - solver-cache:/var/cache/bunny  # the compiled solvers: ~50 s of gcc per arm, once
    healthcheck:
      <<: *health
      test: ["CMD", "bunny", "monitor", "--set", "duration_s=3", "--set", "expect=[arm-control]",
             "--set", "instance=healthcheck-arm-control", "--log-level", "warning"]
      start_period: 180s          # the first start compiles both arms' solvers

  recorder:
    <<: *bunny
    command: ["recorder"]
    environment:
      <<: *bunny-env
      BUNNY_OUTPUT_DIR: /data/recordings
    volumes:
      - ./zenoh:/etc/bunny/zenoh:ro
      - ${BUNNY_RECORDINGS_DIR:-./recordings}:/data/recordings
    healthcheck:
      <<: *health
      test: ["CMD", "bunny", "monitor", "--set", "duration_s=3", "--set", "expect=[recorder]",
             "--set", "instance=healthcheck-recorder", "--log-level", "warning"]

  # The live view (Foxglove WebSocket): inside its container it binds every address (expose=true:
  # the container's own network); the host publishes it on its loopback alone, as the router's port.
  view:
    <<: *bunny
    command: ["view"]
    environment:
      <<: *bunny-env
      BUNNY_HOST: 0.0.0.0
      BUNNY_EXPOSE: "true"
    ports:
      - "127.0.0.1:8765:8765/tcp"
    healthcheck:
      <<: *health
      test: ["CMD", "bunny", "monitor", "--set", "duration_s=3", "--set", "expect=[view]",
             "--set", "instance=healthcheck-view", "--log-level", "warning"]

  # A learned policy driving through arm-control's and hand-retarget's checks: `--profile policy`,
  # with the training run's output (or a checkpoint) at $BUNNY_POLICY_DIR (docs/policies.md):
  #   docker compose -f deploy/docker-compose.yml build robot-driver      # the bunny image, its base
  #   BUNNY_POLICY_DIR=outputs/act-pick-place docker compose -f deploy/docker-compose.yml --profile policy up -d
  policy-runner:
    <<: *bunny
    image: bunny-teleop-lerobot:0.1.0
    build: { context: .., dockerfile: deploy/Dockerfile.lerobot }   # FROM the bunny image: build that first
    profiles: [policy]
    depends_on: [router, arm-control]
    command: ["policy-runner"]
    environment:
      <<: *bunny-env
      BUNNY_POLICY: /policy
      BUNNY_RECORD_TASK: pick-place
    volumes:
      - ./zenoh:/etc/bunny/zenoh:ro
      - ${BUNNY_POLICY_DIR:-./policy}:/policy:ro
    healthcheck:
      <<: *health
      test: ["CMD", "bunny", "monitor", "--set", "duration_s=3", "--set", "expect=[policy-runner]",
             "--set", "instance=healthcheck-policy-runner", "--log-level", "warning"]
      start_period: 60s

volumes:
  solver-cache:
  haptics-calibration:
