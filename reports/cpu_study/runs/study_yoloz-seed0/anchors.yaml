anchors:
- - - 2.0
    - 2.75
  - - 2.54
    - 3.67
  - - 3.28
    - 4.71
- - - 4.19
    - 5.97
  - - 5.37
    - 7.69
  - - 7.16
    - 10.28
- - - 9.72
    - 13.88
  - - 13.81
    - 19.84
  - - 21.79
    - 31.4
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
aat_after: 7.413913238930097
recomputed: true
replaced: true
message: 'anchors replaced: BPR 0.9993 -> 1.0000'
