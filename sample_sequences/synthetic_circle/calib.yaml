fx: 225.0
fy: 225.0
cx: 159.5
cy: 119.5
baseline: 0.12
width: 320
height: 240
rate_hz: 10.0
