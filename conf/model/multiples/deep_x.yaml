# @package model
# Study variant "deep" at X: the X width with the next scale's depth.
depth_multiple: 1.67
width_multiple: 1.25
