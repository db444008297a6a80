name: paper
initial_position: [0.0, 0.0, -0.5, -1.3]
trajectory:
  type: sines
  amplitude: [0.6, 0.3, 0.35, 0.4]
  frequency: [0.1, 0.13, 0.17, 0.21]
  phase: [0.0, 0.0, 0.0, 0.0]
  ramp_time: 2.0
force:
  period: 20.0
  segments:
  - start: 0.5
    end: 3.0
    frame: base
    kind: constant
    value: [0.0, 0.0, -6.0]
  - start: 3.0
    end: 5.0
    frame: base
    kind: ramp
    from: [0.0, 0.0, -6.0]
    to: [6.0, 4.0, -2.0]
  - start: 5.0
    end: 8.0
    frame: base
    kind: sine
    offset: [0.0, 0.0, 0.0]
    amplitude: [6.0, 0.0, 6.0]
    frequency: 0.5
    phase: [0.0, 0.0, 1.5707963]
  - start: 8.0
    end: 10.0
    frame: tool
    kind: constant
    value: [0.0, 0.0, -8.0]
  - start: 10.0
    end: 11.5
    frame: tool
    kind: constant
    value: [0.0, 7.0, 0.0]
  - start: 11.5
    end: 13.0
    frame: tool
    kind: constant
    value: [0.0, -7.0, 0.0]
  - start: 13.0
    end: 15.5
    frame: tool
    kind: ramp
    from: [-8.0, 0.0, 0.0]
    to: [8.0, 0.0, 0.0]
  - start: 15.5
    end: 18.5
    frame: base
    kind: sine
    offset: [0.0, 0.0, -3.0]
    amplitude: [0.0, 7.0, 3.0]
    frequency: 1.0
    phase: [0.0, 0.0, 0.0]
