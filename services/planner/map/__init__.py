"""The planner's map: the keyframe graph, its places and landmarks, the objectives, and the stored state."""
