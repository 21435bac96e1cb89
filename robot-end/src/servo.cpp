#include "dammrl/servo.hpp"

#include <cmath>

namespace dammrl {

PidBank::PidBank(std::vector<Gains> gains, double dt_s, double derivative_tc_s, double output_limit,
                 double bumpless_tc_s, double tracking_tc_s)
    : gains_(std::move(gains)), dt_(dt_s) {
    double tf = derivative_tc_s;
    pole_ = tf / (tf + dt_s);
    fgain_ = 1.0 / (tf + dt_s);
    limit_ = output_limit;
    decay_ = bumpless_tc_s > 0 ? std::exp(-dt_s / bumpless_tc_s) : 0.0;
    for (const Gains& g : gains_) aw_.push_back(g.ki > 0 ? 1.0 / (g.ki * tracking_tc_s) : 0.0);
    reset(0);
}

void PidBank::set(int index) {
    active_ = index;
    const Gains& g = gains_[static_cast<size_t>(index)];
    kp_ = g.kp;
    ki_ = g.ki;
    kd_ = g.kd;
    awk_ = aw_[static_cast<size_t>(index)];
}

void PidBank::reset(int index) {
    e_prev_ = deriv_ = integ_ = offset_ = 0.0;
    set(index);
}

void PidBank::prime(double error) {
    deriv_ = integ_ = offset_ = 0.0;
    e_prev_ = error;
}

void PidBank::select(int index) {
    if (index == active_) return;
    const Gains& g = gains_[static_cast<size_t>(index)];
    if (decay_ > 0.0) offset_ += ((kp_ - g.kp) * e_prev_ + (ki_ - g.ki) * integ_ + (kd_ - g.kd) * deriv_);
    set(index);
}

double PidBank::step(double error) {
    deriv_ = pole_ * deriv_ + fgain_ * (error - e_prev_);
    double v = kp_ * error + ki_ * integ_ + kd_ * deriv_ + offset_;
    double u = v < -limit_ ? -limit_ : (v > limit_ ? limit_ : v);
    integ_ += dt_ * (error + awk_ * (u - v));
    offset_ *= decay_;
    e_prev_ = error;
    return u;
}

ServoCommand servo_command(const proto::CommandPayload& c) {
    ServoCommand s;
    s.enable = c.enable != 0;
    s.mode = c.mode;
    s.indicator = c.indicator;
    s.machine_index = c.machine_index;
    s.human_index = c.human_index;
    s.ref_time_s = c.ref_time_s;
    s.ref_angle_rad = c.ref_angle_rad;
    s.ref_velocity_rad_s = c.ref_velocity_rad_s;
    s.ref_acceleration_rad_s2 = c.ref_acceleration_rad_s2;
    s.torque_nm = c.torque_nm;
    return s;
}

Servo::Servo(const ServoConfig& cfg) : cfg_(&cfg) {
    double dt = cfg.servo_dt_s;
    tau_max_ = cfg.motor_limit_nm;
    machine_ = PidBank(cfg.machine_pid, dt, cfg.derivative_time_constant_s, tau_max_, cfg.bumpless_time_constant_s,
                       cfg.tracking_time_constant_s);
    std::vector<Gains> human = cfg.human_pd;
    human.push_back(Gains{});                       // the rest slot: no drive
    rest_index_ = static_cast<int>(cfg.human_pd.size());
    human_ = PidBank(human, dt, cfg.derivative_time_constant_s, cfg.human_torque_limit_nm,
                     cfg.bumpless_time_constant_s, cfg.tracking_time_constant_s);
    human_.reset(rest_index_);
    inv_dp_max_ = 1.0 / cfg.dp_max_n;
    ref_step_ = cfg.reference_rate_limit_rad_s > 0 ? cfg.reference_rate_limit_rad_s * dt : 0.0;
}

void Servo::disable() {
    machine_.reset(machine_.active());
    human_.reset(rest_index_);
    servo_on_ = false;
    has_ref_prev_ = false;
}

double Servo::reference(const ServoCommand& cmd, double t, double theta_meas) {
    double dt = t - cmd.ref_time_s;
    if (dt > 0.5) dt = 0.5;                  // a stale command: hold rather than extrapolate further
    else if (!(dt >= 0.0)) dt = 0.0;         // a reference time in the future: hold its sample
    double ref = cmd.ref_angle_rad + dt * (cmd.ref_velocity_rad_s + 0.5 * dt * cmd.ref_acceleration_rad_s2);
    double lo = cfg_->ref_lo_rad, hi = cfg_->ref_hi_rad;
    if (!(lo <= ref && ref <= hi)) {
        if (ref != ref) {
            fault = ServoFault::NonFiniteReference;
            ref = has_ref_prev_ ? ref_prev_ : theta_meas;
        } else {
            ref = ref < lo ? lo : hi;
        }
    }
    if (ref_step_ > 0) {
        double prev = has_ref_prev_ ? ref_prev_ : theta_meas;
        if (ref > prev + ref_step_) ref = prev + ref_step_;
        else if (ref < prev - ref_step_) ref = prev - ref_step_;
    }
    ref_prev_ = ref;
    has_ref_prev_ = true;
    return ref;
}

ServoOutput Servo::step(const ServoCommand& cmd, double t, double theta_meas, double dp_meas) {
    ServoOutput out;
    double raw, motor, tau_m = 0.0, tau_h = 0.0;
    if (cmd.enable && cmd.mode == proto::MODE_SELECTION) {
        human_.select(cmd.human_index >= 0 ? cmd.human_index : rest_index_);
        machine_.select(cmd.machine_index);
        double x_h = dp_meas * inv_dp_max_;
        double err = reference(cmd, t, theta_meas) - theta_meas;
        if (!servo_on_) {                    // bumpless enable: start from the present error
            human_.prime(x_h);
            machine_.prime(err);
            servo_on_ = true;
        }
        tau_h = human_.step(x_h);
        tau_m = machine_.step(err);
        raw = tau_m + tau_h;
        motor = raw < -tau_max_ ? -tau_max_ : (raw > tau_max_ ? tau_max_ : raw);
    } else {
        raw = motor = cmd.enable ? cmd.torque_nm : 0.0;
        servo_on_ = false;
        has_ref_prev_ = false;
    }
    const double tmin = cfg_->torque_min_nm, tmax = cfg_->torque_max_nm;
    if (!(tmin <= motor && motor <= tmax)) {     // NaN-safe: a NaN torque becomes 0 and a fault
        if (motor != motor) {
            motor = tau_m = tau_h = 0.0;
            fault = ServoFault::NonFiniteTorque;
        } else {
            motor = motor < tmin ? tmin : tmax;
        }
    }
    out.saturated = motor != raw;
    out.motor_nm = motor;
    out.machine_nm = tau_m;
    out.human_nm = tau_h;
    return out;
}

}  // namespace dammrl
