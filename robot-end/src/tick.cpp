// The real-time side of RobotEnd: tick(). No allocation, no system call, no lock: it reads the
// session hand-over (atomics), pops validated commands from a lock-free ring, runs the servo and
// pushes one sample per sensor period into another ring.
#include <cmath>

#include "dammrl/robot_end.hpp"

namespace dammrl {

Tick RobotEnd::tick(const Sensors& s, double t) {
    Tick out;
    RtState& rt = rt_;
    int64_t g = gen_.load(std::memory_order_acquire);
    if (g != rt.gen) {                          // a session started or ended
        rt.gen = g;
        Prepared* p = pending_.load(std::memory_order_acquire);
        rt.active = active_.load(std::memory_order_acquire) && p != nullptr;
        if (rt.active) {
            rt.p = p;
            rt.t0 = t;
            rt.n = 0;
            rt.cmd = ServoCommand{};
            rt.cmd_seq = proto::kNoCommand;
            rt.sums[0] = rt.sums[1] = rt.sums[2] = 0.0;
            rt.sat = rt.at_stop = false;
            rt.omega_prev = 0.0;
        }
    }
    if (!rt.active) {
        out.status = s.deadman_pressed ? proto::DEADMAN_PRESSED : 0;
        return out;
    }
    const ServoConfig& cfg = rt.p->cfg;
    Servo& servo = rt.p->servo;
    const double ts = t - rt.t0;

    // protections on the sensors after the previous servo sample, in every mode
    if (stop_owner_.load(std::memory_order_acquire) == 0) {
        RtStop why;
        if (rt.n > 0) {
            double omega = s.velocity_rad_s;
            double ahead = omega + (omega - rt.omega_prev);
            rt.omega_prev = omega;
            if (servo.fault != ServoFault::None) {
                why = {StopCode::ServoFault, ts, double(static_cast<int>(servo.fault)), 0, 0};
            } else if (!(cfg.ref_lo_rad <= s.angle_rad && s.angle_rad <= cfg.ref_hi_rad)) {
                why = {StopCode::RangeOfMotion, ts, s.angle_rad, cfg.ref_lo_rad, cfg.ref_hi_rad};
            } else if (!(std::fabs(omega) <= cfg.speed_limit_rad_s && std::fabs(ahead) <= cfg.speed_limit_rad_s)) {
                why = {StopCode::SpeedLimit, ts, omega, ahead, cfg.speed_limit_rad_s};
            }
        }
        if (why.code != StopCode::None) {
            int expected = 0;
            rt_stop_ = why;
            stop_owner_.compare_exchange_strong(expected, 2, std::memory_order_acq_rel);
        }
    }
    bool stopped = stop_owner_.load(std::memory_order_acquire) != 0;
    rt.at_stop = rt.at_stop || s.at_mechanical_stop;

    // one sample per sensor period: the readings now, the means over the period just ended
    if (rt.n % cfg.decimation == 0) {
        SampleRecord rec;
        rec.gen = rt.gen;
        rec.k = rt.n / cfg.decimation;
        proto::SensorPayload& p = rec.payload;
        p.time_s = static_cast<double>(rec.k) * cfg.sensor_period_s;
        p.angle_rad = s.angle_rad;
        p.front_pressure_n = s.front_pressure_n;
        p.back_pressure_n = s.back_pressure_n;
        const int dec = cfg.decimation;
        p.motor_torque_nm = rec.k ? rt.sums[0] / dec : 0.0;
        p.machine_torque_nm = rec.k ? rt.sums[1] / dec : 0.0;
        p.human_pd_torque_nm = rec.k ? rt.sums[2] / dec : 0.0;
        uint16_t st = 0;
        if (rt.cmd.enable && s.deadman_pressed && !stopped) st |= proto::DRIVE_ENABLED;
        if (stopped) st |= proto::PROTECTIVE_STOP;
        if (s.deadman_pressed) st |= proto::DEADMAN_PRESSED;
        if (rt.at_stop) st |= proto::AT_STOP;
        if (rt.sat) st |= proto::TORQUE_SATURATED;
        if (s.sensor_fault) st |= proto::SENSOR_FAULT;
        p.status = st;
        p.indicator = static_cast<int8_t>(rt.cmd.enable ? rt.cmd.indicator : 0);
        p.command_seq = rt.cmd_seq;
        samples_.push(rec);                       // full: the link thread is gone; the sample is dropped
        out.sample_published = true;
        out.sample = p;
        rt.sums[0] = rt.sums[1] = rt.sums[2] = 0.0;
        rt.sat = rt.at_stop = false;
    }

    // the enable switch and the sensor self-test: the sample above shows the switch as read (as the
    // Python robot, whose protections run once per period after the sample), the drive is off from now
    if (!stopped && (!s.deadman_pressed || s.sensor_fault)) {
        int expected = 0;
        rt_stop_ = {s.deadman_pressed ? StopCode::SensorFault : StopCode::Deadman, ts, 0, 0, 0};
        stopped = stop_owner_.compare_exchange_strong(expected, 2, std::memory_order_acq_rel) || expected != 0;
    }

    // commands that arrived before this servo sample, in order
    while (const CommandRecord* c = commands_.front()) {
        if (c->gen != rt.gen) { commands_.pop(); continue; }
        if (!(c->arrival_s <= ts + 1e-12)) break;
        rt.cmd = c->cmd;
        rt.cmd_seq = c->seq;
        if (!rt.cmd.enable) servo.disable();
        if (opt_.trace) applied_.push(AppliedRecord{rt.n, c->seq, c->cmd});
        applied_count_.fetch_add(1, std::memory_order_relaxed);
        commands_.pop();
    }
    if ((stopped || !s.deadman_pressed) && rt.cmd.enable) {
        double ref_time = rt.cmd.ref_time_s;
        rt.cmd = ServoCommand{};
        rt.cmd.ref_time_s = ref_time;
        servo.disable();
    }
    ServoOutput o = servo.step(rt.cmd, ts, s.angle_rad, s.front_pressure_n - s.back_pressure_n);
    rt.sums[0] += o.motor_nm;
    rt.sums[1] += o.machine_nm;
    rt.sums[2] += o.human_nm;
    rt.sat = rt.sat || o.saturated;
    ++rt.n;
    last_tick_s_.store(ts, std::memory_order_release);

    out.motor_torque_nm = o.motor_nm;
    out.drive_enabled = rt.cmd.enable && s.deadman_pressed && !stopped;
    out.indicator = rt.cmd.enable ? rt.cmd.indicator : 0;
    out.status = static_cast<uint16_t>((out.drive_enabled ? proto::DRIVE_ENABLED : 0) |
                                       (stopped ? proto::PROTECTIVE_STOP : 0) |
                                       (s.deadman_pressed ? proto::DEADMAN_PRESSED : 0));
    out.session_active = true;
    return out;
}

}  // namespace dammrl
