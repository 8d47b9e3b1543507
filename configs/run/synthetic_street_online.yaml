# ES-PTAM-like online tracking and mapping on the synthetic street: a GT bootstrap keyframe, then maps
# only from tracked poses; ATE / ARE against GT.
sequence: synthetic_street
mode: online
map-source: derdnet
filter: orig
num-planes: 100
alignment: se3
# A keyframe when the camera has moved 5 % of the median scene depth (or the map covers under 70 % of
# what it covered from the last keyframe). Over 1-4 s on 2 cores: 16 keyframes, unaligned ATE 5.5 cm,
# whole loop 10x slower than real time; 0.2 gives 6 keyframes, 9.0 cm, 6x.
keyframe-ratio: 0.05
map-latency: 0
parallel-mapping: false
