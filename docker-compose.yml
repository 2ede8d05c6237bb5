# A router-based deployment: zenohd as the rendezvous point, the compensation server connected to it.
# Team AIs connect to tcp/<host>:7447 (Docker does not pass UDP multicast, so scouting stays off).
#   docker compose up -d
#   ffcomp fleet --connect tcp/127.0.0.1:7447
services:
  zenohd:
    image: eclipse/zenoh:1.10.2
    init: true
    # the REST plugin only runs when given a port: curl http://localhost:8000/ffcomp/fleet
    command: ["--no-multicast-scouting", "--listen", "tcp/[::]:7447", "--rest-http-port", "8000"]
    ports: ["7447:7447/tcp", "8000:8000/tcp"]
    restart: unless-stopped

  ffcomp:
    build: .
    init: true
    depends_on: [zenohd]
    # Client mode through the router; recording and snapshots persist in the volume.
    command: ["serve", "--mode", "client", "--connect", "tcp/zenohd:7447",
              "--data", "/data"]
    volumes: ["ffcomp-data:/data"]
    restart: unless-stopped

volumes:
  ffcomp-data:
