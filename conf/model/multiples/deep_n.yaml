# @package model
# Study variant "deep" at N: the N width with the next scale's depth.
depth_multiple: 0.33
width_multiple: 0.25
