"""Vision library: SIFT extraction, keypoint database, matching, scoring, pruning, decisions."""
