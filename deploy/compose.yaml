# The two_arm cell as separate containers on their own network, one image (deploy/Containerfile) for all:
#
#   deploy/container/build.sh
#   docker-compose -f deploy/compose.yaml up -d
#   docker-compose -f deploy/compose.yaml stop       (the recorder closes its trace)
#   docker-compose -f deploy/compose.yaml down       (the trace stays in the volume <project>_traces)
#
# Each container is one service: the router (it serves the cell), the simulated controller, the gateway, one worker
# per robot (fetching the cell from the router, as on another host), the aggregator, the decider and the recorder,
# writing /traces/two_arm.mcap in a volume. Addresses are fixed (CELL_NET, default 10.233.0: the network is
# CELL_NET.0/24) and names are in every /etc/hosts, so neither Docker's DNS nor its iptables rules are needed
# (dockerd --iptables=false keeps the host's FORWARD policy as it is).
x-service: &service
  image: cellguard:latest
  restart: on-failure  # a crash comes back (the test fails on any restart); a service that starts before the router serves the cell waits up to 20 s for it
  extra_hosts:
    - "router:${CELL_NET:-10.233.0}.2"
    - "sim:${CELL_NET:-10.233.0}.3"
  networks: [cell]

services:
  router:
    <<: *service
    command: router --listen tcp/0.0.0.0:7447 --cell /cells/two_arm.yaml
    networks: {cell: {ipv4_address: "${CELL_NET:-10.233.0}.2"}}
  sim:
    <<: *service
    command: sim /cells/two_arm.yaml --host 0.0.0.0 --port 7550 --truth --start hold --connect tcp/router:7447
    networks: {cell: {ipv4_address: "${CELL_NET:-10.233.0}.3"}}
    depends_on: [router]
  gateway:
    <<: *service
    command: gateway /cells/two_arm.yaml --controller sim:7550 --connect tcp/router:7447
    depends_on: [router, sim]
  worker-ur5:
    <<: *service
    command: worker two_arm --cell-from-network --robot ur5 --connect tcp/router:7447
    depends_on: [router]
  worker-ur10:
    <<: *service
    command: worker two_arm --cell-from-network --robot ur10 --connect tcp/router:7447
    depends_on: [router]
  aggregator:
    <<: *service
    command: aggregator /cells/two_arm.yaml --connect tcp/router:7447
    depends_on: [router]
  decider:
    <<: *service
    command: decider /cells/two_arm.yaml --connect tcp/router:7447
    depends_on: [router]
  recorder:
    <<: *service
    command: record /cells/two_arm.yaml -o /traces/two_arm.mcap --force --connect tcp/router:7447
    volumes: ["traces:/traces"]
    stop_grace_period: 30s
    depends_on: [router]

volumes:
  traces: {}

networks:
  cell:
    ipam:
      config:
        - subnet: "${CELL_NET:-10.233.0}.0/24"
          ip_range: "${CELL_NET:-10.233.0}.128/25"  # the others' addresses, clear of the two fixed ones
