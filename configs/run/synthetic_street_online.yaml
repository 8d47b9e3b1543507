# ES-PTAM-like online tracking and mapping on the synthetic street: a GT bootstrap keyframe, then maps
# only from tracked poses; ATE / ARE against GT.
sequence: synthetic_street
mode: online
map-source: derdnet
filter: orig
num-planes: 100
alignment: se3
