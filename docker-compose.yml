# A router-based deployment: zenohd as the rendezvous point, the compensation server and a
# simulated SSL fleet (the demo) as Zenoh clients of it. Docker passes no UDP multicast, so
# everything connects by TCP and scouting stays off.
#   docker compose up -d
#   ffcomp fleet --mode client --connect tcp/127.0.0.1:7447
#   curl http://127.0.0.1:8000/ffcomp/fleet          # admin replies are JSON: readable through REST
# tests/test_deployment.py checks this file against the Dockerfile and the CLI, and runs the same
# topology with `ffcomp router` in place of zenohd.
services:
  zenohd:
    image: eclipse/zenoh:1.10.2
    init: true
    # the REST plugin only runs when given a port. It maps an HTTP GET to a Zenoh get, admin ops
    # included (a GET on /ffcomp/robot/X/admin/reset resets X): published on the host's loopback
    # only; put an ACL on the router (docs/security.md) before exposing it further
    command: ["--no-multicast-scouting", "--listen", "tcp/[::]:7447", "--rest-http-port", "8000"]
    ports: ["7447:7447/tcp", "127.0.0.1:8000:8000/tcp"]
    restart: unless-stopped

  ffcomp:
    build: .
    init: true
    depends_on: [zenohd]
    # recording and snapshots persist in the volume
    command: ["serve", "--mode", "client", "--connect", "tcp/zenohd:7447", "--data", "/data"]
    volumes: ["ffcomp-data:/data"]
    restart: unless-stopped

  fleet-demo:
    build: .
    init: true
    depends_on: [ffcomp]
    # four simulated SSL robots driven through the router against the server above
    command: ["demo", "--mode", "client", "--connect", "tcp/zenohd:7447", "--out", "/data/demo"]
    volumes: ["ffcomp-data:/data"]

volumes:
  ffcomp-data:
