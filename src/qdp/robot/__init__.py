"""Arms and rigs behind two small contracts (:mod:`qdp.robot.base`): the simulator's
(:mod:`qdp.robot.sim`), a Kinova Gen3 over Kortex (:mod:`qdp.robot.kinova`, optional), RealSense
cameras (:mod:`qdp.robot.realsense`, optional), the safety layer (:mod:`qdp.robot.safety`), the
deployment log (:mod:`qdp.robot.log`) and the cameras' calibration (:mod:`qdp.robot.calibration`)."""
