"""Unit tests of the mirrored hand: when a hand asked to close is ready to (still, and where the
arm says it is), and how its pads share their hold among stacked layers. The cloth itself is
exercised by the workspace's tests/cell.rs and tests/world.rs."""

import unittest

import numpy as np

from agdo_world.physics import CAUGHT_UP_M, REST_WINDOW_S, STILL_AFTER_S, ClothWorld, Gripper

TOP_DOWN = [1.0, 0.0, 0.0, 0.0]


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


class ReadyToClose(unittest.TestCase):
    def setUp(self):
        self.clock = Clock()
        self.g = Gripper("left", [0.0, 0.3, 0.0], clock=self.clock)

    def test_a_hand_that_never_reported_has_reached_nothing(self):
        self.assertFalse(self.g.reached([0.5, 0.0, 0.1]))
        self.assertFalse(self.g.ready_to_close([0.5, 0.0, 0.1]))

    def test_a_still_mirror_where_the_arm_says_it_is_closes(self):
        self.g.report([0.5, 0.0, 0.1], TOP_DOWN, 0.08, False)
        self.clock.t += STILL_AFTER_S + 0.01
        self.assertTrue(self.g.ready_to_close())
        self.assertTrue(self.g.ready_to_close([0.5, 0.0, 0.1 + 0.5 * CAUGHT_UP_M]))

    def test_a_still_mirror_short_of_where_the_arm_says_it_is_waits(self):
        # The state samples of the last motion have not reached the world yet: the mirror
        # stands still where the arm was, and closing there would catch what the arm left.
        self.g.report([0.5, 0.0, 0.3], TOP_DOWN, 0.08, False)
        self.clock.t += 5.0
        self.assertTrue(self.g.still())
        self.assertFalse(self.g.ready_to_close([0.5, 0.0, 0.1]))
        self.assertFalse(self.g.ready_to_close([0.5, 0.0, 0.3 + 2 * CAUGHT_UP_M]))

    def test_a_mirror_still_following_its_path_waits(self):
        self.g.report([0.5, 0.0, 0.3], TOP_DOWN, 0.08, False)
        self.g.report([0.5, 0.0, 0.1], TOP_DOWN, 0.08, True)
        self.clock.t += 5.0
        self.assertTrue(self.g.reached([0.5, 0.0, 0.1]))
        self.assertFalse(self.g.ready_to_close([0.5, 0.0, 0.1]))
        self.g.path.clear()  # the world stepped along it
        self.assertTrue(self.g.ready_to_close([0.5, 0.0, 0.1]))
        np.testing.assert_allclose(self.g.latest[0], [0.5, 0.3, 0.1])


class PinchedLayers(unittest.TestCase):
    """The pads squeeze every layer between them: the hold slots are shared out by layer."""

    def setUp(self):
        self.world = ClothWorld.__new__(ClothWorld)
        self.world.scene = {"cloth": {"material": {"thickness": 0.003}}}

    def test_a_stack_is_pinched_in_every_layer_even_where_one_lies_nearer_the_closing_line(self):
        # Vertices best first: the top layer's (4.5 mm) all nearer the closing line than the
        # layer under it (1.5 mm). Four slots: two of each layer, each layer's best first.
        order = np.array([10, 11, 12, 13, 20, 21])
        zs = np.array([0.0045, 0.0046, 0.0044, 0.0045, 0.0015, 0.0016])
        chosen = self.world._by_layers(order, zs, 4)
        self.assertEqual(sorted(chosen), [10, 11, 20, 21])
        self.assertEqual(self.world._layers(zs[[0, 1, 4, 5]]), 2)

    def test_one_layer_takes_the_best_vertices_in_order(self):
        order = np.array([3, 1, 2])
        self.assertEqual(self.world._by_layers(order, np.array([0.0015, 0.0016, 0.0014]), 2), [3, 1])
        self.assertEqual(self.world._by_layers(order, np.array([0.0015, 0.0016, 0.0014]), 8), [3, 1, 2])


class AtRest(unittest.TestCase):
    """Cloth nobody holds is at rest when its vertices stay where they are over
    `REST_WINDOW_S`, whatever their speeds say (contacts that chatter), and not while it
    creeps; only the speed rule pauses physics."""

    def setUp(self):
        w = ClothWorld.__new__(ClothWorld)
        w.dt, w.settle_speed, w.settle_steps = 0.002, 0.01, 100  # 2 mm allowed in a window
        w.sim_time, w.quiet_steps, w.rest_from, w.resting = 0.0, 0, None, False
        w.grippers, w.tucked, w.tuck_origin = {}, [], None
        self.world = w
        self.base = np.random.default_rng(3).uniform(-0.2, 0.2, (500, 3))

    def run_for(self, seconds, where):
        """Step the clock 20 ms at a time, the vertices where `where(t)` puts them."""
        w = self.world
        for _ in range(int(round(seconds / 0.02))):
            w.sim_time += 0.02
            w.vertices = lambda: where(w.sim_time)
            w._track_rest()

    def test_chattering_cloth_that_stays_in_place_is_at_rest_and_physics_goes_on(self):
        rng = np.random.default_rng(1)
        self.run_for(2.5 * REST_WINDOW_S, lambda t: self.base + rng.normal(0, 2e-4, self.base.shape))
        self.assertTrue(self.world.settled)
        self.assertFalse(self.world.quiet)
        self.assertTrue(self.world.busy())

    def test_cloth_that_creeps_slower_than_the_speed_rule_sees_is_not_at_rest(self):
        # 5 mm/s: 1 mm in the speed rule's 0.2 s, 5 mm over the window where 2 mm is allowed.
        self.run_for(2.5 * REST_WINDOW_S, lambda t: self.base + np.array([0.005 * t, 0.0, 0.0]))
        self.assertFalse(self.world.settled)

    def test_a_grasp_starts_the_window_again(self):
        self.run_for(2.5 * REST_WINDOW_S, lambda t: self.base)
        self.assertTrue(self.world.settled)
        self.world._unsettle()
        self.assertFalse(self.world.settled)
        self.run_for(0.5 * REST_WINDOW_S, lambda t: self.base)
        self.assertFalse(self.world.settled)

    def test_held_cloth_is_judged_by_its_speed_alone(self):
        self.world.holding = lambda: True
        self.run_for(2.5 * REST_WINDOW_S, lambda t: self.base)
        self.assertFalse(self.world.settled)


if __name__ == "__main__":
    unittest.main()
