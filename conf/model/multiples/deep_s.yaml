# @package model
# Study variant "deep" at S: the S width with the next scale's depth.
depth_multiple: 0.67
width_multiple: 0.50
