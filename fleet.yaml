# The default fleet: three simulated bricks, so everything runs on a laptop with
# no brick attached. Replace a link with usb:NAME, serial:/dev/rfcomm0,
# bt:00:16:53:AA:BB:CC or tcp:HOST:PORT to drive real bricks.
name: demo

bricks:
  - name: arm
    link: sim:arm
    motors: {A: shoulder, B: elbow}
    sensors: {S1: touch, S4: ultrasonic}
  - name: base
    link: sim:base?profile=usb
    motors: {B: left, C: right}
    sensors: {S1: touch, S4: ultrasonic}
  - name: scout
    link: sim:scout?profile=bluetooth
    motors: {A: turret}
    sensors: {S4: ultrasonic}
