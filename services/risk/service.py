"""The risk service. For now a skeleton on the bus (liveliness, health); campaigns arrive with
the risk issue, on top of the library in this package."""

from common.service_shell import skeleton_main

main = skeleton_main("risk", "Failure search and failure-rate campaigns (skeleton: liveliness and health only).")
