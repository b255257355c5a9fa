"""MuJoCo contact stiffness (``solref``: time constant [s], damping ratio) of the objects and fixtures.

A geom pair mixes its two solrefs (equal ``solmix``: the mean); the gripper pads have 0.01
(common/robot/iiwa14_wsg50.xml). A constraint's penetration grows with its force and with the time
constant squared. At 0.02 on the objects, a 40 N pinch sank the pads 1–2 mm into a shoe's heel
counter: a long shoe turned 4° in the grasp at the lift and fell out in transport, and mugs turned
in their rim grasps until the handle missed the peg. At 0.005 (2.5 physics steps) the pad contacts
of a held mug fought the arm's servos, which lost track in 4 of 60 rack transports.
"""

OBJECT_SOLREF = (0.01, 1.0)  # mugs and shoes
FIXTURE_SOLREF = (0.02, 1.0)  # table, shelf, rack (0.05 let handles sink through pegs)
