# yaml-language-server: $schema=../../orchestrator/config/fleet.schema.json
# The master/slave pair deployed (README: "Putting programs on bricks"):
#   nbc -O=master.rxe master.nxc && nbc -O=slave.rxe slave.nxc
#   nxtfleet up --once deploy.yaml
# Each brick's program is a local file: `up` uploads it where the brick lacks it or holds
# a different one (as `nxtfleet push` does), starts it, and runs the choreography.
name: pair-deploy

zenoh:
  listen: [tcp/127.0.0.1:7449]     # beside the default fleet's 7447 and pair's 7448

bricks:
  - name: master
    link: sim:master
    program: {file: master.rxe}
    rates: {motor: 0, sensor: 0, display: 2}
  - name: slave
    link: sim:slave?profile=bluetooth
    motors: {A: arm}
    program: {file: slave.rxe}
    rates: {motor: 2, sensor: 0, display: 2, drain: 1, share: 0.9}   # see below

relays:
  - {from: master/10, to: slave/0}   # the orders
  - {from: slave/10, to: master/1}   # the answers

telemetry:
  record: "recordings/{fleet}-{time}.rrd"

choreography:
  - send: {to: master/0, message: go}
  - wait_message: {from: master/11, timeout: 30, equals: done}
  - wait: 3                          # the screens are read once more for the recording
