# The secure variant, for a lab network shared with others: TLS only, a client certificate per
# service (its CN is its identity) and the router's access control (zenoh/secure-router.json5):
# only arm-control may publish arm commands and only hand-retarget hand commands.
#
#   ROUTER_SANS=DNS:router,DNS:$(hostname) deploy/secure/make-test-certs.sh /srv/bunny-tls  # or your CA's
#   BUNNY_TLS_DIR=/srv/bunny-tls docker compose -f deploy/docker-compose.yml \
#       -f deploy/docker-compose.secure.yml --profile sim up -d
#
# BUNNY_TLS_DIR holds ca.pem, router.pem/.key and <service>.pem/.key; the keys must be readable
# by the image's user `bunny` (`docker run --rm --entrypoint id bunny-teleop:0.1.0 -u`).
# Each container mounts its own identity at /etc/bunny/tls/client.{pem,key}.

x-tls: &tls-env
  BUNNY_BUS__CONNECT: "[tls/router:7447]"   # "router" is in the router certificate's SANs
  ZENOH_CONFIG: /etc/bunny/zenoh/secure-client.json5

services:
  router:
    command: ["-c", "/etc/zenoh/router.json5"]   # tls/0.0.0.0:7447, client certificates, access control
    ports: !override
      - "7447:7447/tcp"           # the lab network: the compute host's services connect here
    healthcheck:                  # no REST plugin in the secure router: is it listening on 7447 (0x1D17)?
      test: ["CMD-SHELL", "grep -q ':1D17 00000000:0000 0A' /proc/net/tcp"]
    volumes:
      - ./zenoh/secure-router.json5:/etc/zenoh/router.json5:ro
      - ${BUNNY_TLS_DIR:?set BUNNY_TLS_DIR to the certificates folder}/ca.pem:/etc/bunny/tls/ca.pem:ro
      - ${BUNNY_TLS_DIR}/router.pem:/etc/bunny/tls/router.pem:ro
      - ${BUNNY_TLS_DIR}/router.key:/etc/bunny/tls/router.key:ro

  robot-driver:
    environment: *tls-env
    volumes:
      - ${BUNNY_TLS_DIR}/ca.pem:/etc/bunny/tls/ca.pem:ro
      - ${BUNNY_TLS_DIR}/robot-driver.pem:/etc/bunny/tls/client.pem:ro
      - ${BUNNY_TLS_DIR}/robot-driver.key:/etc/bunny/tls/client.key:ro

  haptics-driver:
    environment: *tls-env
    volumes:
      - ${BUNNY_TLS_DIR}/ca.pem:/etc/bunny/tls/ca.pem:ro
      - ${BUNNY_TLS_DIR}/haptics-driver.pem:/etc/bunny/tls/client.pem:ro
      - ${BUNNY_TLS_DIR}/haptics-driver.key:/etc/bunny/tls/client.key:ro

  pose-bridge:
    environment: *tls-env
    volumes:
      - ${BUNNY_TLS_DIR}/ca.pem:/etc/bunny/tls/ca.pem:ro
      - ${BUNNY_TLS_DIR}/pose-bridge.pem:/etc/bunny/tls/client.pem:ro
      - ${BUNNY_TLS_DIR}/pose-bridge.key:/etc/bunny/tls/client.key:ro

  hand-retarget:
    environment: *tls-env
    volumes:
      - ${BUNNY_TLS_DIR}/ca.pem:/etc/bunny/tls/ca.pem:ro
      - ${BUNNY_TLS_DIR}/hand-retarget.pem:/etc/bunny/tls/client.pem:ro
      - ${BUNNY_TLS_DIR}/hand-retarget.key:/etc/bunny/tls/client.key:ro

  arm-control:
    environment: *tls-env
    volumes:
      - ${BUNNY_TLS_DIR}/ca.pem:/etc/bunny/tls/ca.pem:ro
      - ${BUNNY_TLS_DIR}/arm-control.pem:/etc/bunny/tls/client.pem:ro
      - ${BUNNY_TLS_DIR}/arm-control.key:/etc/bunny/tls/client.key:ro

  recorder:
    environment: *tls-env
    volumes:
      - ${BUNNY_TLS_DIR}/ca.pem:/etc/bunny/tls/ca.pem:ro
      - ${BUNNY_TLS_DIR}/recorder.pem:/etc/bunny/tls/client.pem:ro
      - ${BUNNY_TLS_DIR}/recorder.key:/etc/bunny/tls/client.key:ro

  policy-runner:                  # --profile policy
    environment: *tls-env
    volumes:
      - ${BUNNY_TLS_DIR}/ca.pem:/etc/bunny/tls/ca.pem:ro
      - ${BUNNY_TLS_DIR}/policy-runner.pem:/etc/bunny/tls/client.pem:ro
      - ${BUNNY_TLS_DIR}/policy-runner.key:/etc/bunny/tls/client.key:ro

  view:
    environment: *tls-env
    volumes:
      - ${BUNNY_TLS_DIR}/ca.pem:/etc/bunny/tls/ca.pem:ro
      - ${BUNNY_TLS_DIR}/view.pem:/etc/bunny/tls/client.pem:ro
      - ${BUNNY_TLS_DIR}/view.key:/etc/bunny/tls/client.key:ro
