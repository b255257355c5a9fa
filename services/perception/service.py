"""The perception service. For now a skeleton on the bus (liveliness, health); the keypoint
network and segmentation arrive with the kPAM issue."""

from common.service_shell import skeleton_main

main = skeleton_main("perception", "RGB-D + calibration -> keypoints (skeleton: liveliness and health only).")
