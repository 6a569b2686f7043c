# For users on GitHub: the runners' kernel has vcan as a module, so the vcan tests run natively.
# (This workflow cannot be exercised on the machines this bench is developed on.)
name: ci
on: [push, pull_request]
jobs:
  test:
    runs-on: ubuntu-latest
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      - name: System packages
        run: |
          sudo apt-get update
          sudo apt-get install -y cmake gcc make can-utils linux-modules-extra-$(uname -r)
      - name: vcan0 (CAN FD, mtu 72)
        run: |
          sudo modprobe vcan
          sudo ip link add dev vcan0 type vcan
          sudo ip link set vcan0 mtu 72
          sudo ip link set up vcan0
      - name: Tests
        run: make test
      - name: vcan tests, natively
        run: sudo -E env "PATH=$PATH" scripts/vcan-test
