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
- P3
- P4
- P5
strides:
- 8
- 16
- 32
mode: check
num_boxes: 8898
anchor_t: 4.0
bpr_before: 0.9031242975949652
aat_before: 1.9472915261856596
bpr_after: 1.0
aat_after: 7.4079568442346595
recomputed: true
replaced: true
message: 'anchors replaced: BPR 0.9031 -> 1.0000'
