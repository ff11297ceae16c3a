"""The controller names every eval tool takes besides a policy file, each with the preset it flies: a
bare name flies the paper preset, `-full` the full one. Plain data, so that a tool can list the names
before anything imports JAX."""

# the PID (`blimpjax.envs.pid.PIDController`, its own gains)
PID_PRESETS = {"pid": "paper", "pid-full": "full"}
# the teacher's PID with its continuous commands: what a residual agent corrects
TEACHER_PID_PRESETS = {"teacher-pid": "paper", "teacher-pid-full": "full"}
# the privileged planner (`blimpjax.control.planner`): a ceiling, not a controller for the blimp
PLANNER_PRESETS = {"planner": "paper", "planner-full": "full"}
# the PID flown at the blimp's own altitude (`blimpjax.control.controllers.OwnAltitude`): the reward check's
# lazy controller, which reaches a target only where it lies at the altitude already flown
LAZY_PRESETS = {"lazy-pid": "paper"}
# the PID in the paper preset's 7 discrete actions as the trainer's teacher flies it, by its `--teacher-gains`
# set: `teacher-sphere` the main job's, `teacher-hold` it slowing down from 50 m, `teacher-swift` it aiming at
# low targets themselves, `teacher` the earlier gains
TEACHERS = {
    "teacher": "teacher",
    "teacher-swift": "swift",
    "teacher-sphere": "sphere",
    "teacher-hold": "hold",
}
CONTROLLER_NAMES = (*PID_PRESETS, *TEACHERS, *TEACHER_PID_PRESETS, *PLANNER_PRESETS, *LAZY_PRESETS)
