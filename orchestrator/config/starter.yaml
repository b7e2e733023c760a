# yaml-language-server: $schema={schema}
# The default fleet: three simulated bricks, so everything runs on a laptop with
# no brick attached. Replace a link with usb:NAME, serial:/dev/rfcomm0,
# bt:00:16:53:AA:BB:CC or tcp:HOST:PORT to drive real bricks.
name: demo

# zenoh:                          # the defaults
#   mode: peer                    # peer | client
#   listen: [tcp/127.0.0.1:7447]  # bridges connect here
#   connect: []
#   config: null                  # a Zenoh JSON5 file, relative to this one

bricks:
  - name: arm
    link: sim:arm
    motors: {A: shoulder, B: elbow}
    sensors: {S1: touch, S4: ultrasonic}
    program: echo.rxe             # copies inbox k to response box k+10
    rates: {display: 1}           # its LCD into the recording, once a second
  - name: base
    link: sim:base?profile=usb
    motors: {B: left, C: right}
    sensors: {S1: touch, S4: ultrasonic}
    program: echo.rxe
    rates: {display: 1}
  - name: scout
    link: sim:scout?profile=bluetooth
    motors: {A: turret}
    sensors: {S4: ultrasonic}

relays:
  - {from: arm/10, to: base/0}    # arm's response box 10 -> base's inbox 0

telemetry:
  record: "recordings/{fleet}-{time}.rrd"

# `nxtfleet up --once` runs this and exits with a summary.
choreography:
  - move: {arm.shoulder: 360@75, base.left: -180@50, scout.turret: 90@40}
  - wait: 0.2
  - tone: {brick: arm, frequency: 440, duration: 200}
  # hello goes arm/0 -> (echo) arm/10 -> (relay) base/0 -> (echo) base/10
  - send: {to: arm/0, message: hello}
  - wait_message: {from: base/10, timeout: 5, equals: hello}
  - move: {arm.shoulder: -360@75, base.left: 180@50}
