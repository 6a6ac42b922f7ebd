"""agdo_world: the simulated cell of agdo on MuJoCo. A flex cloth built from the category's
template lies on a table; kinematic grippers mirror the two FR3 arms of the command plane; a
closing gripper holds the cloth between its finger pads; the camera renders RGB-D frames from
the same state and publishes them on the camera key. See `server.py` for the node and
`physics.py` for what is simulated."""
