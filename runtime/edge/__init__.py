"""The edge sensor node: what runs on each smart camera (a Jetson). Detection and segmentation,
keypoints, PnP-RANSAC, the floor plane, point segments and ICP, association, turn models; its
output is one 84-byte object message per object (edgemap.messages). Imports no backend module."""
