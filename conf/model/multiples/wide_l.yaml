# @package model
# Study variant "wide" at L: the next scale's width with the L depth.
depth_multiple: 1.00
width_multiple: 1.25
