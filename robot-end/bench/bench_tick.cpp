// The worst case of RobotEnd::tick over a million servo samples (a 1 kHz loop's budget is 1 ms).
//
// A configured session (setting 3's banks) on the simulated pedal: the tick pops a command every
// 10 samples (cue and PID switches, references moving), pushes a sample every 10, runs the
// servo. Only tick() is timed (steady_clock around the call). Prints one JSON object.
// Usage: bench_tick [N]
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <vector>

#include "../sim/pedal.hpp"
#include "dammrl/robot_end.hpp"

using namespace dammrl;

int main(int argc, char** argv) {
    const long n = argc > 1 ? std::atol(argv[1]) : 1000000;
    sim::Subject subject;
    RobotEndOptions opt;
    RobotEnd end(opt);
    ServoConfig cfg;
    cfg.machine_pid = {Gains{12, 1.2, 12}, Gains{6, 0.6, 6}};
    cfg.human_pd = {Gains{5, 0, 0.1}, Gains{2.5, 0, 0.05}};
    cfg.torque_min_nm = -20;
    cfg.torque_max_nm = 30;
    cfg.ref_lo_rad = -25 * M_PI / 180;
    cfg.ref_hi_rad = 35 * M_PI / 180;
    cfg.reference_rate_limit_rad_s = 120 * M_PI / 180;
    cfg.speed_limit_rad_s = 1e9;          // the benchmark's reference is not a patient's: no stop
    end.local_session(cfg);
    sim::Pedal pedal(subject, 1e-3, 20.0, 1);
    std::vector<double> ns(static_cast<size_t>(n));
    SampleRecord rec;
    uint32_t seq = 0;
    for (long i = 0; i < n; ++i) {
        const double t = static_cast<double>(i) * 1e-3;
        if (i % 10 == 0) {
            ServoCommand c;
            c.enable = true;
            c.indicator = static_cast<int>((i / 1000) % 3) - 1;
            c.machine_index = static_cast<int>((i / 700) % 2);
            c.human_index = static_cast<int>((i / 1300) % 3) - 1;
            c.ref_time_s = t;
            c.ref_angle_rad = 0.3 * std::sin(0.5 * t);
            c.ref_velocity_rad_s = 0.15 * std::cos(0.5 * t);
            end.local_command(c, seq++, t);
            while (end.local_sample(rec)) {
            }
        }
        Sensors s = pedal.sensors();
        auto t0 = std::chrono::steady_clock::now();
        Tick tk = end.tick(s, t);
        auto t1 = std::chrono::steady_clock::now();
        ns[static_cast<size_t>(i)] = std::chrono::duration<double, std::nano>(t1 - t0).count();
        pedal.step(tk.motor_torque_nm, tk.indicator);
    }
    std::vector<double> sorted = ns;
    std::sort(sorted.begin(), sorted.end());
    auto q = [&](double p) { return sorted[static_cast<size_t>(p * static_cast<double>(n - 1))]; };
    long over_100us = 0;
    for (double x : ns) over_100us += x > 1e5 ? 1 : 0;
    double mean = 0;
    for (double x : ns) mean += x;
    mean /= static_cast<double>(n);
    std::printf("{\"benchmark\": \"robot_end_tick\", \"ticks\": %ld, \"mean_ns\": %.1f, \"p50_ns\": %.1f, "
                "\"p99_ns\": %.1f, \"p999_ns\": %.1f, \"max_ns\": %.1f, \"budget_ns\": 1000000, "
                "\"worst_case_of_budget\": %.6f, \"ticks_over_100us\": %ld, \"stopped\": %s}\n",
                n, mean, q(0.5), q(0.99), q(0.999), sorted.back(), sorted.back() / 1e6, over_100us, end.stopped() ? "true" : "false");
    return end.stopped() ? 1 : 0;
}
