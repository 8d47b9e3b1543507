# ES-PTAM-like online tracking and mapping on the synthetic street: a GT bootstrap keyframe, then maps
# only from tracked poses; ATE / ARE against GT.
sequence: synthetic_street
mode: online
map-source: derdnet
filter: orig
num-planes: 100
alignment: se3
# A keyframe when the camera has moved 5 % of the median scene depth (or the map covers under 70 % of
# what it covered from the last keyframe), and only when the mapper is free.
keyframe-ratio: 0.05
# Keyframes are built in a mapping thread beside the tracker and enter the map 2 DSI windows (0.2 s of
# sequence time) after their keyframe time: the same poses on any machine. One ensemble member per
# keyframe map halves the network time. Over 1-4 s on 2 cores (benchmarks/bench_online.py): 10
# keyframes, unaligned ATE 5.7 cm / ARE 0.33°, whole loop 2.8x slower than real time. Sequential
# mapping with the full ensemble (--no-parallel-mapping --map-latency 0 --map-members 2): 16
# keyframes, 5.5 cm / 0.46°, 6.2x.
map-latency: 2
parallel-mapping: true
map-members: 1
