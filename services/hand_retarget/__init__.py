"""Hand retargeting: the operator's finger keypoints -> joint commands of each robot hand."""
