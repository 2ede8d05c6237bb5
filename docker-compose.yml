# A router-based deployment: zenohd as the rendezvous point, two compensation servers sharing one
# fleet (each owns the robots the hash gives it and takes the other's over if it dies) and a
# simulated SSL fleet (the demo), all Zenoh clients of the router. Docker passes no UDP multicast,
# so everything connects by TCP and scouting stays off.
#   docker compose up -d
#   ffcomp fleet --mode client --connect tcp/127.0.0.1:7447     # every robot and its owner
#   curl http://127.0.0.1:8000/ffcomp/fleet/*                   # one JSON listing per server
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

  # Two servers, one fleet. A stable --server-id keeps each one's share of the robots across
  # restarts; each has its own data volume (one server per data directory).
  ffcomp-a:
    build: .
    init: true
    depends_on: [zenohd]
    command: ["serve", "--mode", "client", "--connect", "tcp/zenohd:7447", "--server-id", "ffcomp-a",
              "--data", "/data"]
    volumes: ["ffcomp-a-data:/data"]
    restart: unless-stopped

  ffcomp-b:
    build: .
    init: true
    depends_on: [zenohd]
    command: ["serve", "--mode", "client", "--connect", "tcp/zenohd:7447", "--server-id", "ffcomp-b",
              "--data", "/data"]
    volumes: ["ffcomp-b-data:/data"]
    restart: unless-stopped

  fleet-demo:
    build: .
    init: true
    depends_on: [ffcomp-a, ffcomp-b]
    # simulated SSL robots driven through the router; each robot is served by its owner
    command: ["demo", "--mode", "client", "--connect", "tcp/zenohd:7447", "--out", "/out/demo"]
    volumes: ["demo-out:/out"]

volumes:
  ffcomp-a-data:
  ffcomp-b-data:
  demo-out:
