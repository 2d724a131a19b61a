# @package model
# Study variant "wide" at M: the next scale's width with the M depth.
depth_multiple: 0.67
width_multiple: 1.00
