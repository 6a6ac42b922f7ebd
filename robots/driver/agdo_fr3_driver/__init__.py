"""Robot-PC driver of the agdo FR3 command plane: franky + eclipse-zenoh, one process per rig.

Modules: ``plane`` (message schemas and key expressions, mirroring agdo-robots),
``kinematics`` (FR3 forward/inverse kinematics for the joint-limit check), ``safety`` (the
envelope every command must fit), ``mapping`` (commands onto franky motions, reactions and
gripper calls), ``settings`` (the JSON5 settings file to a zenoh.Config), ``driver`` (the
node), ``franky_sim_rig`` (two franky-sim arms plus the driver, for tests).
"""
