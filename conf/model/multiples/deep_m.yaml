# @package model
# Study variant "deep" at M: the M width with the next scale's depth.
depth_multiple: 1.00
width_multiple: 0.75
