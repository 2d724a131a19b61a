# @package model
# Study variant "wide" at X: the next scale's width with the X depth.
depth_multiple: 1.33
width_multiple: 1.50
