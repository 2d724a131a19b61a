anchors:
- - [10.0, 13.0]
  - [16.0, 30.0]
  - [33.0, 23.0]
- - [30.0, 61.0]
  - [62.0, 45.0]
  - [59.0, 119.0]
- - [116.0, 90.0]
  - [156.0, 198.0]
  - [373.0, 326.0]
levels: [P3, P4, P5]
strides: [8, 16, 32]
mode: check
num_boxes: 8898
anchor_t: 4.0
bpr_before: 1.0
aat_before: 4.13137783771634
bpr_after: 1.0
aat_after: 4.13137783771634
recomputed: false
replaced: false
message: 'anchors kept: BPR 1.0000 >= 0.98'
