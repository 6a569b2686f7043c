# The bench's roles as containers sharing the host's network, so that they see the host's vcan0
# (or can0). Bring vcan0 up on the host first:
#   sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && sudo ip link set vcan0 mtu 72 up
# The Zenoh router serves telemetry on loopback only, with multicast scouting off.
services:
  zenoh:
    image: eclipse/zenoh:1.10.2
    network_mode: host
    command: ["--listen", "tcp/127.0.0.1:7447", "--no-multicast-scouting"]
  plant:
    build: .
    network_mode: host
    volumes: ["./results:/results"]
    command: ["hil-plant", "--bus", "socketcan:vcan0", "--profile", "fd", "--mode", "lockstep",
              "--period", "0.0002", "--duration", "6.5", "--set", "1", "--out", "/results/compose"]
  controller:
    build: .
    network_mode: host
    depends_on: [plant]
    volumes: ["./results:/results"]
    command: ["hil-controller", "--bus", "socketcan:vcan0", "--profile", "fd", "--mode", "lockstep",
              "--period", "0.0002", "--duration", "6.5", "--controller", "dcarc", "--contour", "circle",
              "--set", "1", "--out", "/results/compose"]
