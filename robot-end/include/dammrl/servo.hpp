// The servo bank of the robot end: the machine PIDs and human PDs of CONFIGURE with filtered
// derivative, back-calculation anti-windup and bumpless switching, the rest slot, and the
// second-order reference hold. A scalar copy of submodels.controllers.ControllerBank and of
// the servo part of workbench/robot/sim.py (RobotPhysics.step), equation for equation, in the
// same floating-point order, so a noise-free session equals the Python robot's to 1e-9.
#pragma once

#include <cstdint>
#include <vector>

#include "dammrl/protocol.hpp"

namespace dammrl {

struct Gains {
    double kp = 0, ki = 0, kd = 0;
};

// Everything CONFIGURE decided, combined with the robot's own hard limits (immutable once handed to the servo).
struct ServoConfig {
    std::vector<Gains> machine_pid;
    std::vector<Gains> human_pd;                 // without the rest slot (the servo adds it)
    double derivative_time_constant_s = 0.01;
    double bumpless_time_constant_s = 0.05;
    double tracking_time_constant_s = 0.1;
    double human_torque_limit_nm = 30.0;
    double torque_min_nm = -20.0, torque_max_nm = 30.0;   // the patient's caps
    double pressure_baseline_n = 20.0;
    double dp_max_n = 50.0;                      // normaliser of the human PD input dp / dp_max
    double motor_limit_nm = 43.7;                // saturation of the PID outputs and their sum
    double ref_lo_rad = 0, ref_hi_rad = 0;       // the patient's range, inside the robot's (reference clamp, ROM check)
    double reference_rate_limit_rad_s = 0;       // slew-rate limit of the followed reference (<= 0: none)
    double speed_limit_rad_s = 0;
    double link_timeout_s = 0.25;
    double max_ack_lag_s = 0.5;
    double servo_dt_s = 1e-3;
    int decimation = 10;                         // servo samples per sensor sample
    double sensor_period_s = 0.01;
};

// One loop of ControllerBank (sim.ScalarPidBank): filtered derivative, shared integrator,
// back-calculation anti-windup with tracking constant T_t, bumpless switching by a decaying offset.
class PidBank {
public:
    PidBank() = default;
    PidBank(std::vector<Gains> gains, double dt_s, double derivative_tc_s, double output_limit,
            double bumpless_tc_s, double tracking_tc_s);
    void reset(int index);
    void prime(double error);
    void select(int index);
    double step(double error);
    int active() const { return active_; }
    int size() const { return static_cast<int>(gains_.size()); }

private:
    void set(int index);
    std::vector<Gains> gains_;
    std::vector<double> aw_;
    double dt_ = 1e-3, pole_ = 0, fgain_ = 0, limit_ = 0, decay_ = 0;
    double e_prev_ = 0, deriv_ = 0, integ_ = 0, offset_ = 0;
    double kp_ = 0, ki_ = 0, kd_ = 0, awk_ = 0;
    int active_ = 0;
};

// The command in force, as the servo uses it.
struct ServoCommand {
    bool enable = false;
    uint8_t mode = proto::MODE_SELECTION;
    int indicator = 0;
    int machine_index = 0;
    int human_index = -1;
    double ref_time_s = 0, ref_angle_rad = 0, ref_velocity_rad_s = 0, ref_acceleration_rad_s2 = 0, torque_nm = 0;
};

ServoCommand servo_command(const proto::CommandPayload& c);

// Servo faults (a non-finite value): the drive applies 0 N m and the robot stops.
enum class ServoFault : uint8_t { None = 0, NonFiniteReference = 1, NonFiniteTorque = 2 };

struct ServoOutput {
    double motor_nm = 0, machine_nm = 0, human_nm = 0;
    bool saturated = false;
};

// The servo loop of one configured session: reference hold, banks, saturation, the patient's torque caps.
class Servo {
public:
    Servo() = default;
    explicit Servo(const ServoConfig& cfg);
    // Drive off: hold the sub-controllers reset; re-enabling primes them (bumpless enable).
    void disable();
    // One servo sample at stream time t_s with the measured angle and pressures.
    ServoOutput step(const ServoCommand& cmd, double t_s, double angle_meas_rad, double dp_meas_n);
    ServoFault fault = ServoFault::None;

private:
    double reference(const ServoCommand& cmd, double t_s, double theta_meas);
    const ServoConfig* cfg_ = nullptr;
    PidBank machine_, human_;
    int rest_index_ = 0;
    double inv_dp_max_ = 0, ref_step_ = 0, tau_max_ = 0;
    bool servo_on_ = false, has_ref_prev_ = false;
    double ref_prev_ = 0;
};

}  // namespace dammrl
