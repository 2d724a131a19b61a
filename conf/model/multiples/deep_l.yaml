# @package model
# Study variant "deep" at L: the L width with the next scale's depth.
depth_multiple: 1.33
width_multiple: 1.00
