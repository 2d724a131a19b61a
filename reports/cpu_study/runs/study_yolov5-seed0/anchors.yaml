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
aat_after: 7.413913238930097
recomputed: true
replaced: true
message: 'anchors replaced: BPR 0.9031 -> 1.0000'
