"""Control: LIBERO's OSC_POSE (`osc`), the Panda gripper accumulator (`gripper`) and the physics
substep with the controller in the loop (`stepping`)."""
