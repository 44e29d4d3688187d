"""Non-learnt planner baselines, flown through the same dynamics and command interface as the learnt agents.

Both are the same receding-horizon motion-primitive planner (:mod:`mad.planners.primitives`, in the spirit of
YOPO's primitive library and EGO-Planner's replan-every-frame loop) over a different picture of the world:

- ``privileged``: the true obstacles' signed distance (an upper bound: what a perfect map buys);
- ``depth``: the depth frames within the camera's range, fused over the episode with the true odometry into a
  world-frame clearance map (:mod:`mad.planners.depth_map`), unseen space assumed free.
"""
