"""DAMMRL workbench: identification, multiple-model design, dual-agent RL and deployment for ankle rehabilitation.

The notebook API: every name of ``__all__`` is importable from ``workbench`` (``from workbench import
run_pipeline, SubjectWorkspace, build_files_report``) and is imported from its module on first use,
so the ``workbench`` command line, which imports this package, pays for none of them. The
science is in the packages below: :mod:`identification` (Step 0/3 fits and controller design),
:mod:`rl` (simulation, training, evaluation), :mod:`submodels` (the models and file formats);
``docs/api.md`` walks through Steps 0-3 in Python (``from workbench import redesign`` is the function of
:mod:`workbench.redesign_loop`).
"""

from submodels.lazy import lazy_exports

__version__ = "0.1.0"

_SOURCES = {
    # the per-subject pipeline and its workspace
    "run_pipeline": "workbench.pipeline", "PipelineConfig": "workbench.pipeline",
    "PipelineResult": "workbench.pipeline", "TrainSpec": "workbench.pipeline",
    "bundled_data_dir": "workbench.pipeline", "bundled_recordings": "workbench.pipeline",
    "SubjectWorkspace": "workbench.workspace",
    # reports
    "Report": "workbench.report", "Section": "workbench.report", "Table": "workbench.report",
    "Figure": "workbench.report",
    "build_files_report": "workbench.report_build", "workspace_report": "workbench.report_build",
    "SessionTrace": "workbench.report_traces", "simulate_trace": "workbench.report_traces",
    # Step 3: the design specification, session checks and the redesign loop
    "SessionSpec": "workbench.session_spec", "check_spec": "workbench.session_spec",
    "evaluate_session": "workbench.session_spec",
    "redesign": "workbench.redesign_loop", "RedesignResult": "workbench.redesign_loop",
    "simulate_session": "workbench.redesign_loop",
    # sweeps
    "run_sweep": "workbench.sweep", "SweepResult": "workbench.sweep",
    # Step 2: deployment, the simulated robot, session logs
    "DeployRuntime": "workbench.robot.runtime", "DeployConfig": "workbench.robot.runtime",
    "DeploymentResult": "workbench.robot.runtime", "load_actors": "workbench.robot.runtime",
    "RobotSimServer": "workbench.robot.server", "SafetyLimits": "workbench.robot.safety",
    "read_session_log": "workbench.robot.session_log",
}

__all__ = list(_SOURCES)

lazy_exports(__name__, _SOURCES)
