# The distributed Rotterdam run: a zenoh router, the plant, the coordinator and three
# ASV agents, each process in its own container, all clients of the router.
#
#   docker compose up --build --abort-on-container-exit --exit-code-from plant
#
# The plant writes its results to ./runs/compose-rotterdam (as root, on Linux). The
# compiled CasADi functions are kept in the named volume "cache", shared by the services.

name: cfot

x-cfot: &cfot
  build: .
  image: cfot
  init: true  # signals reach the Python process, which is not PID 1
  depends_on: [router]
  environment:
    ZENOH_CONFIG: /zenoh/client.json5

x-client-config: &client-config
  type: bind
  source: ./deploy/zenoh/client.json5
  target: /zenoh/client.json5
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
    # The run can be joined from this host only: cfot monitor --connect tcp/127.0.0.1:7447 --run rotterdam
    ports: ["127.0.0.1:7447:7447"]
    volumes:
      - type: bind
        source: ./deploy/zenoh/router.json5
        target: /zenoh/router.json5
        read_only: true

  plant:
    <<: *cfot
    command: ["plant", "--run", "rotterdam", "--scenario", "rotterdam", "--config", "constant",
              "--clock", "lockstep", "--out", "/out"]
    volumes:
      - *client-config
      - *cache
      - type: bind
        source: ./runs/compose-rotterdam
        target: /out
        bind: { create_host_path: true }  # the long syntax does not create it otherwise

  coordinator:
    <<: *cfot
    command: ["coordinator", "--run", "rotterdam", "--scenario", "rotterdam", "--config", "constant"]
    volumes: [*client-config, *cache]

  agent1:
    <<: *cfot
    command: ["agent", "--id", "1", "--run", "rotterdam", "--scenario", "rotterdam", "--config", "constant"]
    volumes: [*client-config, *cache]

  agent2:
    <<: *cfot
    command: ["agent", "--id", "2", "--run", "rotterdam", "--scenario", "rotterdam", "--config", "constant"]
    volumes: [*client-config, *cache]

  agent3:
    <<: *cfot
    command: ["agent", "--id", "3", "--run", "rotterdam", "--scenario", "rotterdam", "--config", "constant"]
    volumes: [*client-config, *cache]

volumes:
  cache:
