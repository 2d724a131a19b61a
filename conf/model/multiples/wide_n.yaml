# @package model
# Study variant "wide" at N: the next scale's width with the N depth.
depth_multiple: 0.33
width_multiple: 0.50
