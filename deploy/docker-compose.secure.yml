# The secure profile, as an override of deploy/docker-compose.yml: the router switches to
# deploy/zenohd-secure.json5 (TLS only, mutual authentication, access control by certificate common
# name, default deny) and every DUCF service connects over TLS with its own certificate.
#
#   deploy/make_certs.sh                       # CA + certificates into deploy/certs/ (git-ignored)
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.secure.yml up -d --build
#   ducf status --connect tls/127.0.0.1:7447 --set zenoh.tls_root_ca=deploy/certs/ca.pem \
#       --set zenoh.tls_cert=deploy/certs/monitor.pem --set zenoh.tls_key=deploy/certs/monitor.key
#
# Certificates: each container mounts only what it needs, read-only, under /certs: the CA
# certificate, and its own certificate and key (CN = its role: aggregator, trainer-X, vehicle-X;
# the router: router.pem/router.key, SAN zenohd). A compromised vehicle container therefore holds
# no key that could speak for a trainer or the aggregator. Set $DUCF_CERTS to use another directory.
# The commands are those of docker-compose.yml plus the three [zenoh] TLS settings
# (common/config.py ZenohParams); tests/unit/test_deploy_files.py checks that they stay so. The health
# checks are docker-compose.yml's: `ducf health` reads the daemon's own health file, so it needs no
# certificate and no right on the router.
# The ACL (who may put, subscribe, query, serve and declare liveliness on which keys) is generated
# by deploy/secure_profile.py; see its docstring.
#
# One router: the secured profile is not (yet) edge/cloud. Every DUCF service, the sites' included,
# connects to the cloud router `zenohd` over TLS, and the plain site routers zenohd-A … zenohd-D of
# docker-compose.yml are put in a profile nobody enables, so they do not start (nothing depends on
# them), and the site services depend on the cloud router instead and join the cloud network in place
# of their site's (`!override` replaces the plain file's depends_on and networks). Securing site routers would need a certificate and an ACL per site router and mTLS between
# routers; see deploy/README.md.

services:
  zenohd-A: {profiles: ["plain-edge-routers"]}
  zenohd-B: {profiles: ["plain-edge-routers"]}
  zenohd-C: {profiles: ["plain-edge-routers"]}
  zenohd-D: {profiles: ["plain-edge-routers"]}

  zenohd:
    networks: !override [cloud]
    command: ["-c", "/etc/zenoh/zenohd-secure.json5", "--adminspace-permissions", "none"]
    volumes:
      - ./zenohd-secure.json5:/etc/zenoh/zenohd-secure.json5:ro
      - ${DUCF_CERTS:-./certs}/ca.pem:/certs/ca.pem:ro
      - ${DUCF_CERTS:-./certs}/router.pem:/certs/router.pem:ro
      - ${DUCF_CERTS:-./certs}/router.key:/certs/router.key:ro

  aggregator:
    environment:
      DUCF_CONNECT: tls/zenohd:7447
    volumes:
      - ${DUCF_CERTS:-./certs}/ca.pem:/certs/ca.pem:ro
      - ${DUCF_CERTS:-./certs}/aggregator.pem:/certs/aggregator.pem:ro
      - ${DUCF_CERTS:-./certs}/aggregator.key:/certs/aggregator.key:ro
    command: ["ducf", "aggregator", "--log-json", "--set", "federation.checkpoint_dir=/data/checkpoints", "--set", "federation.expected_trainers=4", "--set", "federation.linger=true",
              "--set", "security.trusted_keys=/keys/public.json", "--set", "security.signing_key=/keys/aggregator.key",
              "--set", "zenoh.tls_root_ca=/certs/ca.pem", "--set", "zenoh.tls_cert=/certs/aggregator.pem", "--set", "zenoh.tls_key=/certs/aggregator.key"]

  trainer-A:
    networks: !override [cloud]
    environment:
      DUCF_CONNECT: tls/zenohd:7447
    depends_on: !override
      zenohd:
        condition: service_healthy
    volumes:
      - ${DUCF_CERTS:-./certs}/ca.pem:/certs/ca.pem:ro
      - ${DUCF_CERTS:-./certs}/trainer-A.pem:/certs/trainer-A.pem:ro
      - ${DUCF_CERTS:-./certs}/trainer-A.key:/certs/trainer-A.key:ro
    command: ["ducf", "trainer", "--intersection", "A", "--density", "300", "--log-json", "--set", "store.path=/data/experience",
              "--set", "security.trusted_keys=/keys/public.json", "--set", "security.signing_key=/keys/trainer-A.key",
              "--set", "zenoh.tls_root_ca=/certs/ca.pem", "--set", "zenoh.tls_cert=/certs/trainer-A.pem", "--set", "zenoh.tls_key=/certs/trainer-A.key"]

  vehicle-A:
    networks: !override [cloud]
    environment:
      DUCF_CONNECT: tls/zenohd:7447
    depends_on: !override
      zenohd:
        condition: service_healthy
    volumes:
      - ${DUCF_CERTS:-./certs}/ca.pem:/certs/ca.pem:ro
      - ${DUCF_CERTS:-./certs}/vehicle-A.pem:/certs/vehicle-A.pem:ro
      - ${DUCF_CERTS:-./certs}/vehicle-A.key:/certs/vehicle-A.key:ro
    command: ["ducf", "vehicle", "--intersection", "A", "--density", "300", "--log-json",
              "--set", "security.trusted_keys=/keys/public.json",
              "--set", "zenoh.tls_root_ca=/certs/ca.pem", "--set", "zenoh.tls_cert=/certs/vehicle-A.pem", "--set", "zenoh.tls_key=/certs/vehicle-A.key"]

  trainer-B:
    networks: !override [cloud]
    environment:
      DUCF_CONNECT: tls/zenohd:7447
    depends_on: !override
      zenohd:
        condition: service_healthy
    volumes:
      - ${DUCF_CERTS:-./certs}/ca.pem:/certs/ca.pem:ro
      - ${DUCF_CERTS:-./certs}/trainer-B.pem:/certs/trainer-B.pem:ro
      - ${DUCF_CERTS:-./certs}/trainer-B.key:/certs/trainer-B.key:ro
    command: ["ducf", "trainer", "--intersection", "B", "--density", "900", "--log-json", "--set", "store.path=/data/experience",
              "--set", "security.trusted_keys=/keys/public.json", "--set", "security.signing_key=/keys/trainer-B.key",
              "--set", "zenoh.tls_root_ca=/certs/ca.pem", "--set", "zenoh.tls_cert=/certs/trainer-B.pem", "--set", "zenoh.tls_key=/certs/trainer-B.key"]

  vehicle-B:
    networks: !override [cloud]
    environment:
      DUCF_CONNECT: tls/zenohd:7447
    depends_on: !override
      zenohd:
        condition: service_healthy
    volumes:
      - ${DUCF_CERTS:-./certs}/ca.pem:/certs/ca.pem:ro
      - ${DUCF_CERTS:-./certs}/vehicle-B.pem:/certs/vehicle-B.pem:ro
      - ${DUCF_CERTS:-./certs}/vehicle-B.key:/certs/vehicle-B.key:ro
    command: ["ducf", "vehicle", "--intersection", "B", "--density", "900", "--log-json",
              "--set", "security.trusted_keys=/keys/public.json",
              "--set", "zenoh.tls_root_ca=/certs/ca.pem", "--set", "zenoh.tls_cert=/certs/vehicle-B.pem", "--set", "zenoh.tls_key=/certs/vehicle-B.key"]

  trainer-C:
    networks: !override [cloud]
    environment:
      DUCF_CONNECT: tls/zenohd:7447
    depends_on: !override
      zenohd:
        condition: service_healthy
    volumes:
      - ${DUCF_CERTS:-./certs}/ca.pem:/certs/ca.pem:ro
      - ${DUCF_CERTS:-./certs}/trainer-C.pem:/certs/trainer-C.pem:ro
      - ${DUCF_CERTS:-./certs}/trainer-C.key:/certs/trainer-C.key:ro
    command: ["ducf", "trainer", "--intersection", "C", "--density", "1500", "--log-json", "--set", "store.path=/data/experience",
              "--set", "security.trusted_keys=/keys/public.json", "--set", "security.signing_key=/keys/trainer-C.key",
              "--set", "zenoh.tls_root_ca=/certs/ca.pem", "--set", "zenoh.tls_cert=/certs/trainer-C.pem", "--set", "zenoh.tls_key=/certs/trainer-C.key"]

  vehicle-C:
    networks: !override [cloud]
    environment:
      DUCF_CONNECT: tls/zenohd:7447
    depends_on: !override
      zenohd:
        condition: service_healthy
    volumes:
      - ${DUCF_CERTS:-./certs}/ca.pem:/certs/ca.pem:ro
      - ${DUCF_CERTS:-./certs}/vehicle-C.pem:/certs/vehicle-C.pem:ro
      - ${DUCF_CERTS:-./certs}/vehicle-C.key:/certs/vehicle-C.key:ro
    command: ["ducf", "vehicle", "--intersection", "C", "--density", "1500", "--log-json",
              "--set", "security.trusted_keys=/keys/public.json",
              "--set", "zenoh.tls_root_ca=/certs/ca.pem", "--set", "zenoh.tls_cert=/certs/vehicle-C.pem", "--set", "zenoh.tls_key=/certs/vehicle-C.key"]

  trainer-D:
    networks: !override [cloud]
    environment:
      DUCF_CONNECT: tls/zenohd:7447
    depends_on: !override
      zenohd:
        condition: service_healthy
    volumes:
      - ${DUCF_CERTS:-./certs}/ca.pem:/certs/ca.pem:ro
      - ${DUCF_CERTS:-./certs}/trainer-D.pem:/certs/trainer-D.pem:ro
      - ${DUCF_CERTS:-./certs}/trainer-D.key:/certs/trainer-D.key:ro
    command: ["ducf", "trainer", "--intersection", "D", "--density", "2100", "--log-json", "--set", "store.path=/data/experience",
              "--set", "security.trusted_keys=/keys/public.json", "--set", "security.signing_key=/keys/trainer-D.key",
              "--set", "zenoh.tls_root_ca=/certs/ca.pem", "--set", "zenoh.tls_cert=/certs/trainer-D.pem", "--set", "zenoh.tls_key=/certs/trainer-D.key"]

  vehicle-D:
    networks: !override [cloud]
    environment:
      DUCF_CONNECT: tls/zenohd:7447
    depends_on: !override
      zenohd:
        condition: service_healthy
    volumes:
      - ${DUCF_CERTS:-./certs}/ca.pem:/certs/ca.pem:ro
      - ${DUCF_CERTS:-./certs}/vehicle-D.pem:/certs/vehicle-D.pem:ro
      - ${DUCF_CERTS:-./certs}/vehicle-D.key:/certs/vehicle-D.key:ro
    command: ["ducf", "vehicle", "--intersection", "D", "--density", "2100", "--log-json",
              "--set", "security.trusted_keys=/keys/public.json",
              "--set", "zenoh.tls_root_ca=/certs/ca.pem", "--set", "zenoh.tls_cert=/certs/vehicle-D.pem", "--set", "zenoh.tls_key=/certs/vehicle-D.key"]
