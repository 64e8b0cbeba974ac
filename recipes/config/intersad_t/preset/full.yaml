# @package _global_
# The full protocol: the values of config.yaml and of the body preset, unchanged.
