"""Redeployment to the robot (Procedure Step 2): the link protocol, a simulated robot, the safety layer,
the deployment runtime and crash-safe session logs.

* :mod:`workbench.robot.protocol`: framing and messages of the ``dammrl.robot/1`` link (``docs/protocol.md``).
* :mod:`workbench.robot.sim`: the pedal, servo loop and synthetic subject of the simulated robot.
* :mod:`workbench.robot.server`: :class:`~workbench.robot.server.RobotSimServer` (``workbench robot-sim``):
  its handshake and CONFIGURE validation; :mod:`~workbench.robot.servo_loop` its paced servo loop and
  fault injection; :mod:`~workbench.robot.sim_config` its hard limits and fault schedule.
* :mod:`workbench.robot.safety`: :class:`~workbench.robot.safety.SafetyLayer` and per-patient limits.
* :mod:`workbench.robot.runtime`: :class:`~workbench.robot.runtime.DeployRuntime` (``workbench deploy``):
  set-up and handshake; :mod:`~workbench.robot.deploy_session` its session loop and stop path,
  :mod:`~workbench.robot.deploy_step` the per-sample step, :mod:`~workbench.robot.deploy_result`
  the latency bookkeeping and the result.
* :mod:`workbench.robot.session_log`: the session CSV writer and :func:`~workbench.robot.session_log.read_session_log`.
* :mod:`workbench.robot.check`, :mod:`workbench.robot.check_link`: the conformance checker of a robot end
  (``workbench robot-check``, ``docs/robot-check.md``).

Only the deployment runtime (``runtime``, ``deploy_step``) imports the RL code, so the protocol, the log reader and
the robot simulator stay usable without it.
"""
