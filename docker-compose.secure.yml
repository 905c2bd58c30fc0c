# docker-compose.yml's distributed Rotterdam run in secure mode: every link TLS with
# mutual authentication, under Zenoh's access control (README, "Secure mode").
#
#   .venv/bin/cfot certs certs     # once: ./certs/, an authority and each participant's certificate
#   docker compose -f docker-compose.secure.yml up --build --abort-on-container-exit --exit-code-from plant
#
# Each container is given, read-only, the authority's certificate and its own certificate
# and key, nothing of the others'; the authority's key (certs/ca.key) is given to none.
# The keys are the host user's, mode 0600: the containers read them as root.

name: cfot-secure

x-cfot: &cfot
  build: .
  image: cfot
  init: true  # signals reach the Python process, which is not PID 1
  depends_on: [router]
  environment:
    ZENOH_CONFIG: /zenoh/client.json5

x-client-config: &client-config
  type: bind
  source: ./deploy/zenoh/secure/client.json5
  target: /zenoh/client.json5
  read_only: true

x-authority: &authority
  type: bind
  source: ./certs/ca.pem
  target: /certs/ca.pem
  read_only: true

x-cache: &cache
  type: volume
  source: cache
  target: /cache

services:
  router:
    image: eclipse/zenoh:1.10.2  # the version of the eclipse-zenoh Python package
    init: true
    command: ["-c", "/zenoh/router.json5"]
    # The run can be joined from this host only: cfot monitor --connect tls/127.0.0.1:7447 --run rotterdam --secure certs
    ports: ["127.0.0.1:7447:7447"]
    volumes:
      - type: bind
        source: ./deploy/zenoh/secure/router.json5
        target: /zenoh/router.json5
        read_only: true
      - *authority
      - { type: bind, source: ./certs/router.pem, target: /certs/router.pem, read_only: true }
      - { type: bind, source: ./certs/router.key, target: /certs/router.key, read_only: true }

  plant:
    <<: *cfot
    command: ["plant", "--run", "rotterdam", "--scenario", "rotterdam", "--config", "constant",
              "--clock", "lockstep", "--out", "/out", "--secure", "/certs"]
    volumes:
      - *client-config
      - *cache
      - *authority
      - { type: bind, source: ./certs/plant.pem, target: /certs/plant.pem, read_only: true }
      - { type: bind, source: ./certs/plant.key, target: /certs/plant.key, read_only: true }
      - type: bind
        source: ./runs/compose-secure-rotterdam
        target: /out
        bind: { create_host_path: true }  # the long syntax does not create it otherwise

  coordinator:
    <<: *cfot
    command: ["coordinator", "--run", "rotterdam", "--scenario", "rotterdam", "--config", "constant", "--secure", "/certs"]
    volumes:
      - *client-config
      - *cache
      - *authority
      - { type: bind, source: ./certs/coordinator.pem, target: /certs/coordinator.pem, read_only: true }
      - { type: bind, source: ./certs/coordinator.key, target: /certs/coordinator.key, read_only: true }

  agent1:
    <<: *cfot
    command: ["agent", "--id", "1", "--run", "rotterdam", "--scenario", "rotterdam", "--config", "constant", "--secure", "/certs"]
    volumes:
      - *client-config
      - *cache
      - *authority
      - { type: bind, source: ./certs/agent1.pem, target: /certs/agent1.pem, read_only: true }
      - { type: bind, source: ./certs/agent1.key, target: /certs/agent1.key, read_only: true }

  agent2:
    <<: *cfot
    command: ["agent", "--id", "2", "--run", "rotterdam", "--scenario", "rotterdam", "--config", "constant", "--secure", "/certs"]
    volumes:
      - *client-config
      - *cache
      - *authority
      - { type: bind, source: ./certs/agent2.pem, target: /certs/agent2.pem, read_only: true }
      - { type: bind, source: ./certs/agent2.key, target: /certs/agent2.key, read_only: true }

  agent3:
    <<: *cfot
    command: ["agent", "--id", "3", "--run", "rotterdam", "--scenario", "rotterdam", "--config", "constant", "--secure", "/certs"]
    volumes:
      - *client-config
      - *cache
      - *authority
      - { type: bind, source: ./certs/agent3.pem, target: /certs/agent3.pem, read_only: true }
      - { type: bind, source: ./certs/agent3.key, target: /certs/agent3.key, read_only: true }

volumes:
  cache:
