anchors:
- - - 2.02
    - 2.83
  - - 2.57
    - 3.68
  - - 3.3
    - 4.75
- - - 4.26
    - 6.11
  - - 5.33
    - 7.65
  - - 7.14
    - 10.33
- - - 9.73
    - 13.87
  - - 14.01
    - 20.01
  - - 22.5
    - 31.22
levels:
- P2
- P3
- P4
strides:
- 4
- 8
- 16
mode: auto
num_boxes: 8898
anchor_t: 4.0
bpr_before: 0.9993256911665542
aat_before: 4.415374241402563
bpr_after: 1.0
aat_after: 7.4079568442346595
recomputed: true
replaced: true
message: 'anchors replaced: BPR 0.9993 -> 1.0000'
