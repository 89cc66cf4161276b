"""The executor's autonomous grasp planner (Reichert et al. 2015, appendix).

- :mod:`~telegrasp.executor.planner.closure`: grasp wrench space force-closure test (pure);
- :mod:`~telegrasp.executor.planner.twin`: the kinematic planning twin and manipulator poles;
- :mod:`~telegrasp.executor.planner.planner`: approach stage and point-pole simulation (Eqs. 1-6);
- :mod:`~telegrasp.executor.planner.bench`: perceive -> plan -> execute -> place, per object.
"""
