# @package model
# Study variant "wide" at S: the next scale's width with the S depth.
depth_multiple: 0.33
width_multiple: 0.75
