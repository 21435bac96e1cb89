// The robot's own hard limits (dammrl.robot_limits/1, a flat TOML file of numbers) and the
// validation of CONFIGURE against them: a client may tighten every limit, never loosen one.
// workbench/robot/server.py (RobotLimits, _parse_configure) is the reference.
#pragma once

#include <stdexcept>
#include <string>

#include "dammrl/json.hpp"
#include "dammrl/servo.hpp"

namespace dammrl {

// A refused value: `field` names it (as the Python ConfigError's column), `reason` says why.
struct ConfigError : std::runtime_error {
    ConfigError(std::string field_, const std::string& reason)
        : std::runtime_error("column '" + field_ + "': " + reason), field(field_), why(reason) {}
    std::string field, why;
};

// The pedal's mechanical facts the limits must stay inside.
struct Mechanics {
    double angle_min_rad = -0.5235987755982988;   // -30 deg
    double angle_max_rad = 0.6981317007977318;    // +40 deg
    double torque_limit_nm = 43.7;
};

struct RobotLimits {
    double angle_min_deg = -30, angle_max_deg = 40, torque_min_nm = -43.7, torque_max_nm = 43.7;
    double speed_limit_deg_s = 150, reference_rate_limit_deg_s = 150, reference_acceleration_limit_deg_s2 = 600;
    double reference_lead_s = 0.05, reference_age_s = 1.0, link_timeout_s = 0.25, max_ack_lag_s = 0.5;
    double max_gain = 1000;

    // The built-in limits of a pedal: its stops (in whole nano-degrees) and motor limit.
    static RobotLimits for_mechanics(const Mechanics& m);
    // Read a limits file (TOML subset: comments, `key = number`, `schema = "..."`); throws ConfigError.
    static RobotLimits load(const std::string& path, const Mechanics& m);
    // Range checks and the pedal's stops and motor limit; throws ConfigError naming the field.
    void validate(const Mechanics& m) const;
    json::Value welcome_json() const;   // every limit except max_gain
};

// `value` as a double in lo .. hi, else ConfigError naming `name` (NaN, strings, bools, huge integers refused).
double checked_number(const json::Value* value, const std::string& name, double lo, double hi);

// Validate a CONFIGURE body against the robot's limits; throws ConfigError naming the field.
ServoConfig parse_configure(const json::Value& body, const RobotLimits& lim, const Mechanics& m,
                            double sensor_period_s, double servo_dt_s);

std::string fmt_g(double x);   // like Python's format(x, "g")

}  // namespace dammrl
