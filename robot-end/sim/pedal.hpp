// The simulated pedal behind the robot end's hardware interface: the plant (exact ZOH at the
// servo rate, friction and gravity, mechanical stops), the sensors (quantised noisy encoder, two
// drifting noisy load cells) and the subject's biofeedback response to the displayed indicator,
// from a dammrl.submodels/1 subject file. The C++ copy of workbench/robot/sim.py (RobotPhysics)
// without the servo, in the same order of operations. Its noise comes from std::mt19937_64, so
// only a noise-free session is sample-for-sample equal to the Python one.
#pragma once

#include <random>
#include <string>
#include <vector>

#include "dammrl/json.hpp"
#include "dammrl/limits.hpp"
#include "dammrl/robot_end.hpp"

namespace dammrl::sim {

struct Subject {
    std::string name = "default";
    // plant
    double inertia = 0.05, damping = 2.0, stiffness = 10.0, coulomb = 0.0, gravity = 0.0, smoothing = 0.05;
    double rom_plantar = 0.6981317007977318, rom_dorsi = 0.5235987755982988, torque_limit = 43.7;
    // biofeedback
    std::string structure = "fopdt";
    double gain = 20.0, time_constant = 0.09, wn = 11.0, zeta = 0.7, delay = 0.19;
    // calibration
    double dp_max = 50.0, lever = 0.1;
    // noise
    double counts = 16384, enc_sd = 2e-4, p_sd = 0.5, drift_sd = 0.02, human_sd = 2.0, human_tc = 0.2;

    static Subject load(const std::string& path);     // throws ConfigError naming the field
    Mechanics mechanics() const;
};

// x[k+1] = Ad x[k] + Bd u[k]: the exact ZOH of x' = A x + B u (2 states) over dt.
void zoh(const double a[2][2], const double b[2], double dt, double ad[2][2], double bd[2]);

class Pedal {
public:
    Pedal(const Subject& s, double dt_s, double pressure_baseline_n, uint64_t seed);
    Sensors sensors() const;                   // the readings after the last step
    void step(double motor_nm, int indicator);
    bool deadman = true;
    double theta = 0, omega = 0, theta_meas = 0, front = 0, back = 0, dp_true = 0;
    bool at_stop = false;

private:
    double gauss() { return normal_(rng_); }
    void measure();
    Subject s_;
    double dt_, base_;
    double pa_[6], ha_[6];
    std::vector<int> vhist_;
    size_t vpos_ = 0;
    double xb0_ = 0, xb1_ = 0, human_noise_ = 0, drift_f_ = 0, drift_b_ = 0, hn_a_ = 0, hn_b_ = 0, q_ = 0;
    long step_count_ = 0;
    std::mt19937_64 rng_;
    std::normal_distribution<double> normal_{0.0, 1.0};
};

}  // namespace dammrl::sim
