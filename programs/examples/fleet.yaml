# yaml-language-server: $schema=../../orchestrator/config/fleet.schema.json
# A master/slave pair on a simulated fleet (README: "Real programs on a simulated fleet").
# nxtfleet up --once programs/examples/fleet.yaml
# Each brick's flash is preloaded with its program (?program=, relative to this file);
# `up` starts it, the relays carry the messages, and the recording has both screens.
name: pair

zenoh:
  listen: [tcp/127.0.0.1:7448]     # beside the default fleet's 7447

bricks:
  - name: master
    link: sim:master?program=master.rxe
    program: master.rxe
    rates: {motor: 0, sensor: 0, display: 2}
  - name: slave
    link: sim:slave?program=slave.rxe&profile=bluetooth
    motors: {A: arm}
    program: slave.rxe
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
