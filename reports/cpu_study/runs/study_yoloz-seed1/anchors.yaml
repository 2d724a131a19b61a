anchors:
- - - 2.01
    - 2.89
  - - 2.64
    - 3.78
  - - 3.34
    - 4.82
- - - 4.31
    - 6.22
  - - 5.65
    - 8.14
  - - 7.15
    - 10.14
- - - 9.61
    - 13.74
  - - 14.11
    - 20.07
  - - 22.78
    - 33.24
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
aat_after: 7.4185210159586426
recomputed: true
replaced: true
message: 'anchors replaced: BPR 0.9993 -> 1.0000'
