"""The PyBullet arm and the ``sim`` driver: the paper's equations, the motor law, the lifecycle."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from drivers import get_driver
from drivers.base import ArmDescription, DriverState, JointCommand, JointLimits, JointState
from drivers.sim.config import SimConfig
from drivers.sim.driver import SimDriver
from drivers.sim.physics import PyBulletArm
from runtime.arm.models import GRAVITY, TwoLinkArm
from runtime.config import RunConfig
from runtime.control.hardware import arm_description, build_driver
from runtime.errors import BadInput, ConfigError, DriverFault

KP = np.array([200.0, 60.0])
KD = np.array([5.0, 2.0])
KD_WELL_DAMPED = np.array([20.0, 6.0])  # damping ratio about 0.6 and 0.95: settles within 2 s
ZERO = np.zeros(2)


def config(plane: str = "vertical", **changes: object) -> RunConfig:
    return RunConfig().replace(**{"arm.plane": plane, "loop.clock": "lockstep", **changes})


def true_arm(plane: str) -> TwoLinkArm:
    """The arm of runtime/paper/PAPER.md, Table I's true values, gravity in the vertical plane."""
    return TwoLinkArm(2.0, 2.0, 0.5, gravity=GRAVITY if plane == "vertical" else 0.0)


def state(arm: PyBulletArm) -> JointState:
    out = JointState.zeros(arm.joints)
    arm.read(out.q, out.qd, out.tau)
    return out


@pytest.fixture
def make_arm():
    arms: list[PyBulletArm] = []

    def make(cfg: RunConfig) -> PyBulletArm:
        arms.append(PyBulletArm(arm_description(cfg), cfg.driver.settings))
        return arms[-1]

    yield make
    for arm in arms:
        arm.close()


# -- the paper's equations ------------------------------------------------------------------


@pytest.mark.parametrize("plane", ["vertical", "horizontal"])
def test_torques_of_the_equations_produce_their_accelerations(make_arm, plane):
    # One semi-implicit Euler step: qd1 = qd0 + dt * qdd(q0, qd0, tau). Applying the paper's
    # inverse-dynamics torque for a chosen qdd must give back that qdd, at random states.
    arm = make_arm(config(plane, **{"driver.sim.substeps": 1}))
    model = true_arm(plane)
    rng = np.random.default_rng(3)
    for _ in range(20):
        q, qd, qdd = rng.uniform(-2, 2, 2), rng.uniform(-2, 2, 2), rng.uniform(-5, 5, 2)
        tau = model.inverse_dynamics(q, qd, qdd)
        arm.reset_state(q, qd)
        arm.step(ZERO, ZERO, ZERO, ZERO, tau, steps=1)
        after = state(arm)
        measured_qdd = (after.qd - qd) / arm.physics_dt
        np.testing.assert_allclose(measured_qdd, qdd, atol=1e-6 * (1 + np.abs(qdd).max()))
        np.testing.assert_allclose(after.tau, tau, rtol=0, atol=1e-12)


def rk4_zoh(model: TwoLinkArm, q0, qd0, tau: np.ndarray, period: float, inner: int):
    """The equations integrated by RK4, ``inner`` steps per period, tau held over each period."""
    x = np.concatenate([q0, qd0]).astype(float)
    out = np.empty((tau.shape[0] + 1, 4))
    out[0] = x
    h = period / inner

    for k, u in enumerate(tau):

        def f(x, u=u):
            return np.concatenate([x[2:], model.forward_dynamics(x[:2], x[2:], u)])

        for _ in range(inner):
            k1 = f(x)
            k2 = f(x + h / 2 * k1)
            k3 = f(x + h / 2 * k2)
            k4 = f(x + h * k3)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        out[k + 1] = x
    return out


def open_loop_error(plane: str, substeps: int) -> float:
    """Max angle difference (rad) between PyBullet and an RK4 of the equations over 1 s.

    The input: the torques that make the true arm follow the paper's path (23), held over each
    1 ms control period, played open loop (kp = kd = 0).
    """
    cfg = config(plane, **{"driver.sim.substeps": substeps})
    model = true_arm(plane)
    t = np.arange(1000) * cfg.period
    qD = np.repeat((-5 / 3 * t**3 + 5 / 2 * t**2)[:, None], 2, axis=1)
    qdD = np.repeat((-5 * t**2 + 5 * t)[:, None], 2, axis=1)
    qddD = np.repeat((-10 * t + 5)[:, None], 2, axis=1)
    tau = model.inverse_dynamics(qD, qdD, qddD)
    sim = np.empty((len(t) + 1, 2))
    with PyBulletArm(arm_description(cfg), cfg.driver.settings) as arm:
        arm.reset_state(ZERO, ZERO)
        sim[0] = state(arm).q
        for k in range(len(t)):
            arm.step(ZERO, ZERO, ZERO, ZERO, tau[k])
            sim[k + 1] = state(arm).q
    reference = rk4_zoh(model, ZERO, ZERO, tau, cfg.period, inner=8)
    assert sim[-1].min() > 0.5  # the arm really went somewhere: the path rises 0.83 rad
    return float(np.abs(sim - reference[:, :2]).max())


@pytest.mark.parametrize("plane", ["vertical", "horizontal"])
def test_trajectory_matches_the_equations(plane):
    # Stated tolerance: 1.5e-3 rad (0.09 deg) over 1 s at the default 4 substeps (0.25 ms).
    # The difference is PyBullet's first-order semi-implicit Euler step, so it must shrink in
    # proportion to the step: four times more substeps, about four times less error.
    coarse = open_loop_error(plane, 4)
    assert coarse < 1.5e-3, f"PyBullet departs from the equations by {coarse:.2e} rad"
    fine = open_loop_error(plane, 16)
    assert fine < coarse / 3, f"error does not fall with the step: {coarse:.2e} -> {fine:.2e}"


# -- the motor law --------------------------------------------------------------------------


def test_impedance_law_holds_a_set_point_against_gravity(make_arm):
    arm = make_arm(config("vertical"))
    q_set = np.array([0.4, -0.3])
    arm.reset_state(np.array([0.2, 0.1]), ZERO)
    hold = true_arm("vertical").gravity_torque(q_set)
    for _ in range(3000):
        arm.step(q_set, ZERO, KP, KD_WELL_DAMPED, hold)
    s = state(arm)
    np.testing.assert_allclose(s.q, q_set, atol=1e-6)
    np.testing.assert_allclose(s.qd, 0.0, atol=1e-5)
    np.testing.assert_allclose(s.tau, hold, atol=1e-3)


def test_stiffness_alone_balances_gravity_at_an_offset(make_arm):
    # Without feedforward the arm sags until kp (q_ref - q) equals the gravity torque at q.
    arm = make_arm(config("vertical"))
    q_set = np.array([0.0, 0.0])
    arm.reset_state(q_set, ZERO)
    for _ in range(3000):
        arm.step(q_set, ZERO, KP, KD_WELL_DAMPED, ZERO)
    s = state(arm)
    gravity = true_arm("vertical").gravity_torque(s.q)
    np.testing.assert_allclose(KP * (q_set - s.q), gravity, rtol=1e-4, atol=1e-6)
    assert np.all(s.q < -0.01)  # it sagged: gravity pulls the angles down


def test_a_slow_arm_never_falls_asleep(make_arm):
    # Bullet's sleeping would freeze a creeping arm and then ignore small torques.
    arm = make_arm(config("horizontal"))
    arm.reset_state(ZERO, np.array([1e-4, 0.0]))
    for _ in range(5000):
        arm.step(ZERO, ZERO, ZERO, ZERO, ZERO)
    np.testing.assert_allclose(state(arm).q[0], 5e-4, rtol=1e-6)  # 5 s at 1e-4 rad/s
    arm.step(ZERO, ZERO, ZERO, ZERO, np.array([0.01, 0.0]))
    assert state(arm).qd[0] > 1e-4


def test_torque_is_clamped_to_the_limit_at_every_step(make_arm):
    cfg = config("horizontal", **{"arm.limits.torque": [5.0, 2.0]})
    arm = make_arm(cfg)
    arm.reset_state(ZERO, ZERO)
    arm.step(np.array([3.0, -3.0]), ZERO, KP, KD, ZERO, steps=1)
    np.testing.assert_array_equal(state(arm).tau, [5.0, -2.0])
    # The arm accelerates at the clamped torque, not the commanded one.
    qdd = (state(arm).qd - 0.0) / arm.physics_dt
    expected = true_arm("horizontal").forward_dynamics(ZERO, ZERO, np.array([5.0, -2.0]))
    np.testing.assert_allclose(qdd, expected, rtol=1e-6)
    arm.step(ZERO, ZERO, ZERO, ZERO, np.array([-100.0, 100.0]), steps=1)
    np.testing.assert_array_equal(state(arm).tau, [-5.0, 2.0])


def test_a_nan_command_is_refused_before_it_reaches_the_physics(make_arm):
    arm = make_arm(config("vertical"))
    arm.reset_state(np.array([0.1, 0.2]), ZERO)
    with pytest.raises(DriverFault, match="non-finite"):
        arm.step(np.array([np.nan, 0.0]), ZERO, KP, KD, ZERO)
    np.testing.assert_array_equal(state(arm).q, [0.1, 0.2])  # the state is untouched
    arm.step(np.array([0.1, 0.2]), ZERO, KP, KD, ZERO)
    assert np.all(np.isfinite(state(arm).q))


# -- plant differences ----------------------------------------------------------------------


def test_viscous_friction_slows_a_free_arm(make_arm):
    free = make_arm(config("horizontal"))
    damped = make_arm(config("horizontal", **{"driver.sim.friction": [0.5, 0.5]}))
    for arm in (free, damped):
        arm.reset_state(ZERO, np.array([2.0, 0.0]))
        for _ in range(200):
            arm.step(ZERO, ZERO, ZERO, ZERO, ZERO)
    free_speed, damped_speed = np.abs(state(free).qd[0]), np.abs(state(damped).qd[0])
    assert damped_speed < 0.9 * free_speed
    np.testing.assert_array_equal(state(damped).tau, 0.0)  # friction is not motor torque


def test_coulomb_friction_sticks_below_and_slips_above(make_arm):
    arm = make_arm(config("horizontal", **{"driver.sim.coulomb": [1.0, 1.0]}))
    arm.reset_state(ZERO, ZERO)
    for _ in range(200):
        arm.step(ZERO, ZERO, ZERO, ZERO, np.array([0.8, 0.0]))
    assert np.abs(state(arm).q).max() < 1e-6  # 0.8 N m < 1 N m of friction: it sticks
    for _ in range(200):
        arm.step(ZERO, ZERO, ZERO, ZERO, np.array([2.0, 0.0]))
    # 2 N m slips the shoulder against 1 N m of friction. The elbow's reaction torque
    # (D21 qdd1, about 0.3 N m) stays below its friction, so the arm turns as one rigid body of
    # inertia D11(q2 = 0): q1 = (2 - 1) / D11 * t^2 / 2 after t = 0.2 s.
    d11 = true_arm("horizontal").mass_matrix(ZERO)[0, 0]
    s = state(arm)
    np.testing.assert_allclose(s.q[0], (2.0 - 1.0) / d11 * 0.2**2 / 2, rtol=0.03)
    assert abs(s.q[1]) < 1e-6


def test_payload_at_the_tip_adds_its_gravity_torque(make_arm):
    payload = 1.5
    arm = make_arm(config("vertical", **{"driver.sim.payload_kg": payload}))
    q_set = np.array([0.3, -0.7])
    arm.reset_state(q_set, ZERO)
    bare = true_arm("vertical").gravity_torque(q_set)
    c1, c12 = np.cos(q_set[0]), np.cos(q_set.sum())
    extra = payload * GRAVITY * 0.5 * np.array([c1 + c12, c12])
    for _ in range(2000):
        arm.step(q_set, ZERO, KP, KD_WELL_DAMPED, bare + extra)
    np.testing.assert_allclose(state(arm).q, q_set, atol=1e-5)


def test_sensor_noise_has_the_configured_spread_and_seed(make_arm):
    cfg = config("horizontal", **{"driver.sim.noise_rad": 0.01, "driver.sim.noise_seed": 7})
    a, b = make_arm(cfg), make_arm(cfg)
    samples = np.array([state(a).q for _ in range(4000)])
    assert abs(samples.std() - 0.01) < 0.0005
    assert abs(samples.mean()) < 0.0005
    np.testing.assert_array_equal(np.array([state(b).q for _ in range(4000)]), samples)
    np.testing.assert_array_equal(state(a).qd, 0.0)  # only positions are noisy


def test_the_slow_disturbance_is_a_torque_the_motor_does_not_report(make_arm):
    """A torque A sin(2 pi t / P) on the shoulder of the horizontal arm, no motor torque: the
    arm accelerates as the paper's equations say under that torque alone, and the reported
    motor torque stays zero (the load is the world's, not the motor's)."""
    period = 0.2
    cfg = config("horizontal", **{"driver.sim.disturbance": [2.0, 0.0],
                                  "driver.sim.disturbance_period_s": period})
    arm = make_arm(cfg)
    model, dt = true_arm("horizontal"), 1e-3
    q, qd = np.array([0.3, 0.6]), np.zeros(2)
    arm.reset_state(q, qd)
    for tick in range(50):  # a quarter of the period
        push = np.array([2.0 * np.sin(2 * np.pi * tick * dt / period), 0.0])
        for _ in range(10):  # the model integrated finer than the sim's 4 substeps
            qdd = np.linalg.solve(model.mass_matrix(q[None])[0],
                                  push - model.inverse_dynamics(q[None], qd[None],
                                                                np.zeros((1, 2)))[0])
            qd = qd + qdd * dt / 10
            q = q + qd * dt / 10
        arm.step(ZERO, ZERO, ZERO, ZERO, ZERO)
        assert np.all(state(arm).tau == 0.0)
    moved = state(arm).q - np.array([0.3, 0.6])
    np.testing.assert_allclose(moved, q - np.array([0.3, 0.6]), rtol=0.03, atol=1e-6)
    assert abs(moved[0]) > 1e-3  # rad: it did move the arm


def test_bad_urdf_and_joint_count_are_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="driver.sim.urdf"):
        missing = config(**{"driver.sim.urdf": str(tmp_path / "missing.urdf")})
        PyBulletArm(arm_description(missing), missing.driver.settings)
    ones = np.ones(3)
    three = ArmDescription(("a", "b", "c"), JointLimits(-ones, ones, ones, ones), 1e-3)
    with pytest.raises(ConfigError, match="movable joints"):
        PyBulletArm(three, SimConfig(friction=[0.0] * 3, coulomb=[0.0] * 3,
                                     disturbance=[0.0] * 3))
    with pytest.raises(ConfigError, match=r"^driver.sim.friction: needs one entry per joint"):
        PyBulletArm(three)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="X11 displays are Linux's")
def test_gui_without_a_display_is_bad_input_not_a_dead_process(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    with pytest.raises(BadInput, match="display"):
        PyBulletArm(arm_description(config()), gui=True)


# -- the driver -----------------------------------------------------------------------------


def command(tau_ff=ZERO, q_ref=ZERO) -> JointCommand:
    return JointCommand(np.array(q_ref, float), ZERO.copy(), KP, KD, np.array(tau_ff, float))


def test_registry_finds_the_sim_driver():
    assert get_driver("sim") is SimDriver
    assert SimDriver.name == "sim"


def test_driver_lifecycle_and_context_manager():
    cfg = config("vertical")
    with build_driver(cfg) as driver:
        assert isinstance(driver, SimDriver)
        assert driver.state is DriverState.OPEN
        with pytest.raises(DriverFault, match="write"):
            driver.write(command())
        s = driver.read(JointState.zeros(2))
        np.testing.assert_array_equal(s.q, 0.0)  # opened at rest at q = 0
        driver.enable()
        driver.write(command(tau_ff=[10.0, 1.0]))
        assert np.any(driver.read(s).q != 0.0)
        driver.disable()
        np.testing.assert_array_equal(driver.read(s).tau, 0.0)  # motors off
        with pytest.raises(DriverFault):
            driver.write(command())
    assert driver.state is DriverState.CLOSED
    assert driver.arm is None
    driver.close()  # twice is fine


def test_close_after_an_exception_leaves_nothing_open():
    driver = build_driver(config("vertical"))
    with pytest.raises(RuntimeError, match="boom"):
        with driver:
            driver.enable()
            driver.write(command(tau_ff=[5.0, 0.0]))
            raise RuntimeError("boom")
    assert driver.state is DriverState.CLOSED
    driver.close()
    with pytest.raises(DriverFault):
        driver.reset_state(ZERO, ZERO)


def test_write_advances_one_control_period_and_clamps_feedforward():
    cfg = config("horizontal", **{"driver.sim.substeps": 4, "arm.limits.torque": [3.0, 1.0]})
    twin_arm = PyBulletArm(arm_description(cfg), cfg.driver.settings)
    with build_driver(cfg) as driver, twin_arm as twin:
        driver.enable()
        driver.reset_state(ZERO, ZERO)
        twin.reset_state(ZERO, ZERO)
        ff = np.array([50.0, -50.0])
        driver.write(JointCommand(ZERO, ZERO, ZERO, ZERO, ff))
        twin.step(ZERO, ZERO, ZERO, ZERO, np.array([3.0, -1.0]), steps=4)
        s = driver.read(JointState.zeros(2))
        np.testing.assert_array_equal(s.q, state(twin).q)
        np.testing.assert_array_equal(s.tau, [3.0, -1.0])


def test_two_drivers_in_one_process_are_independent():
    cfg = config("vertical")
    with build_driver(cfg) as a, build_driver(cfg) as b:
        assert a.arm.client != b.arm.client
        a.enable()
        b.enable()
        a.reset_state(np.array([0.5, 0.5]), ZERO)
        for _ in range(10):
            a.write(command(q_ref=[0.5, 0.5]))
            b.write(command())
        assert a.read(JointState.zeros(2)).q[0] > 0.4
        assert b.read(JointState.zeros(2)).q[0] < 0.0


def test_lockstep_runs_are_identical_bit_for_bit():
    def run() -> np.ndarray:
        cfg = config("vertical", **{"driver.sim.noise_rad": 0.001})
        out = np.empty((300, 2))
        with build_driver(cfg) as driver:
            driver.enable()
            s = JointState.zeros(2)
            for k in range(300):
                driver.write(command(tau_ff=[15.0 * np.sin(k / 50), 2.0], q_ref=[0.1, 0.0]))
                out[k] = driver.read(s).q
        return out

    np.testing.assert_array_equal(run(), run())


# -- stdout stays clean ---------------------------------------------------------------------


def test_pybullet_banner_is_kept_off_stdout():
    plain = subprocess.run(
        [sys.executable, "-c", "import pybullet"], capture_output=True, text=True, timeout=60
    )
    assert "pybullet build time" in plain.stdout + plain.stderr  # the banner this test hides
    ours = subprocess.run(
        [sys.executable, "-c", "import drivers.sim.physics; print('after')"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert ours.returncode == 0, ours.stderr
    assert ours.stdout == "after\n"
    assert "pybullet build time" not in ours.stderr
