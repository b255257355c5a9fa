"""MuJoCo contact stiffness (``solref``: time constant [s], damping ratio) of the objects and fixtures.

A geom pair takes the mean of its two solrefs (equal ``solmix``, no ``priority``); the gripper pads
have 0.01 (common/robot/iiwa14_wsg50.xml). A constraint's penetration grows with its force and with
the time constant squared: held objects are stiff so that a 40 N pinch does not sink the pads into
them and let them turn in the grasp; MuJoCo wants at least two 2 ms steps (docs/results.md, kPAM).
"""

OBJECT_SOLREF = (0.01, 1.0)  # mugs and shoes (0.02 let held objects turn; 0.005 fought the arm's servos)
FIXTURE_SOLREF = (0.02, 1.0)  # table, shelf, rack (0.05 let handles sink through pegs)
