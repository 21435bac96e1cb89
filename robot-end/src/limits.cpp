#include "dammrl/limits.hpp"

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <set>
#include <sstream>
#include <utility>

namespace dammrl {

namespace {
constexpr double kPi = 3.14159265358979323846;
double degrees(double r) { return r * (180.0 / kPi); }
double radians(double d) { return d * (kPi / 180.0); }

struct LimitField {
    const char* name;
    double RobotLimits::*member;
    double lo, hi;
};
const LimitField kFields[] = {
    {"angle_min_deg", &RobotLimits::angle_min_deg, -180.0, 0.0},
    {"angle_max_deg", &RobotLimits::angle_max_deg, 0.0, 180.0},
    {"torque_min_nm", &RobotLimits::torque_min_nm, -1e4, 0.0},
    {"torque_max_nm", &RobotLimits::torque_max_nm, 0.0, 1e4},
    {"speed_limit_deg_s", &RobotLimits::speed_limit_deg_s, 1e-3, 1e4},
    {"reference_rate_limit_deg_s", &RobotLimits::reference_rate_limit_deg_s, 1e-3, 1e4},
    {"reference_acceleration_limit_deg_s2", &RobotLimits::reference_acceleration_limit_deg_s2, 1e-3, 1e6},
    {"reference_lead_s", &RobotLimits::reference_lead_s, 0.0, 1.0},
    {"reference_age_s", &RobotLimits::reference_age_s, 1e-3, 10.0},
    {"link_timeout_s", &RobotLimits::link_timeout_s, 1e-3, 10.0},
    {"max_ack_lag_s", &RobotLimits::max_ack_lag_s, 1e-3, 10.0},
    {"max_gain", &RobotLimits::max_gain, 1e-6, 1e6},
};

std::string trim(const std::string& s) {
    size_t a = s.find_first_not_of(" \t\r"), b = s.find_last_not_of(" \t\r");
    return a == std::string::npos ? std::string() : s.substr(a, b - a + 1);
}

// Python's repr of a float for messages ("0.5", "1e-308", "nan").
std::string repr(double x) { return json::py_repr(x); }
}  // namespace

std::string fmt_g(double x) {
    if (std::isnan(x)) return "nan";
    if (std::isinf(x)) return x > 0 ? "inf" : "-inf";
    char buf[40];
    std::snprintf(buf, sizeof buf, "%g", x);
    return buf;
}

double checked_number(const json::Value* v, const std::string& name, double lo, double hi) {
    std::string range = fmt_g(lo) + " .. " + fmt_g(hi);
    if (!v || !v->is_number()) {
        std::string text = !v ? "None" : v->kind == json::Kind::String ? v->text.substr(0, 40)
                                                                          : json::dump(*v).substr(0, 40);
        throw ConfigError(name, "must be a number, got " + (v ? json::type_name(*v) : std::string("NoneType")) + " '" +
                                    text + "'");
    }
    if (v->kind == json::Kind::BigInt)
        throw ConfigError(name, "must be a number in " + range + ", got an integer of " +
                                    std::to_string(v->bigint_bits) + " bits");
    double x = v->number;
    if (!(lo <= x && x <= hi)) throw ConfigError(name, "must be a number in " + range + ", got " + repr(x));
    return x;
}

RobotLimits RobotLimits::for_mechanics(const Mechanics& m) {
    RobotLimits l;
    l.angle_min_deg = std::nearbyint(degrees(m.angle_min_rad) * 1e9) / 1e9;
    l.angle_max_deg = std::nearbyint(degrees(m.angle_max_rad) * 1e9) / 1e9;
    l.torque_min_nm = -m.torque_limit_nm;
    l.torque_max_nm = m.torque_limit_nm;
    return l;
}

void RobotLimits::validate(const Mechanics& m) const {
    for (const auto& f : kFields) {
        json::Value v = json::Value::make_number(this->*f.member);
        checked_number(&v, f.name, f.lo, f.hi);
    }
    if (!(angle_min_deg < 0.0 && 0.0 < angle_max_deg)) throw ConfigError("angle_min_deg", "the range of motion must contain 0 deg");
    if (!(torque_min_nm < 0.0 && 0.0 < torque_max_nm)) throw ConfigError("torque_min_nm", "the torque caps must straddle 0 N m");
    double lo = degrees(m.angle_min_rad), hi = degrees(m.angle_max_rad);
    std::string motor = "beyond the motor limit " + fmt_g(m.torque_limit_nm) + " N m";
    if (!(angle_min_deg >= lo - 1e-9)) throw ConfigError("angle_min_deg", fmt_g(angle_min_deg) + " is below the mechanical stop " + fmt_g(lo) + " deg");
    if (!(angle_max_deg <= hi + 1e-9)) throw ConfigError("angle_max_deg", fmt_g(angle_max_deg) + " is beyond the mechanical stop " + fmt_g(hi) + " deg");
    if (!(-torque_min_nm <= m.torque_limit_nm)) throw ConfigError("torque_min_nm", fmt_g(torque_min_nm) + " is " + motor);
    if (!(torque_max_nm <= m.torque_limit_nm)) throw ConfigError("torque_max_nm", fmt_g(torque_max_nm) + " is " + motor);
}

RobotLimits RobotLimits::load(const std::string& path, const Mechanics& m) {
    std::ifstream in(path);
    if (!in) throw ConfigError("limits", "cannot read the robot limits file " + path);
    RobotLimits l = for_mechanics(m);
    std::string line;
    int lineno = 0;
    while (std::getline(in, line)) {
        ++lineno;
        bool quoted = false;
        for (size_t i = 0; i < line.size(); ++i) {     // strip a comment outside a string
            if (line[i] == '"') quoted = !quoted;
            if (line[i] == '#' && !quoted) { line.resize(i); break; }
        }
        line = trim(line);
        if (line.empty()) continue;
        std::string where = path + " line " + std::to_string(lineno);
        size_t eq = line.find('=');
        if (eq == std::string::npos || line[0] == '[')
            throw ConfigError("limits", "invalid TOML (" + where + "): expected `key = value` (tables are not part of dammrl.robot_limits/1)");
        std::string key = trim(line.substr(0, eq)), val = trim(line.substr(eq + 1));
        if (key == "schema") {
            if (val != "\"dammrl.robot_limits/1\"") throw ConfigError("schema", "'schema' must be 'dammrl.robot_limits/1' (" + where + ")");
            continue;
        }
        const LimitField* f = nullptr;
        for (const auto& cand : kFields) if (key == cand.name) f = &cand;
        if (!f) throw ConfigError(key, "unknown robot limit in " + path);
        std::string num;
        for (char c : val) if (c != '_') num += c;
        char* end = nullptr;
        double x = std::strtod(num.c_str(), &end);
        if (num.empty() || end == num.c_str() || *end != '\0' || num == "nan" || num == "inf")
            throw ConfigError(key, "must be a number, got '" + val + "' (" + where + ")");
        l.*(f->member) = x;
    }
    try {
        l.validate(m);
    } catch (const ConfigError& e) {
        throw ConfigError(e.field, e.why + " (" + path + ")");
    }
    return l;
}

json::Value RobotLimits::welcome_json() const {
    json::Value o = json::Value::make_object();
    for (const auto& f : kFields)
        if (std::string(f.name) != "max_gain") o.set(f.name, json::Value::make_number(this->*f.member));
    return o;
}

namespace {
std::vector<Gains> parse_bank(const json::Value& body, const std::string& name, bool pid, double max_gain) {
    const json::Value* raw = body.find(name);
    if (!raw || raw->kind != json::Kind::List || raw->array->empty() || raw->array->size() > 250)
        throw ConfigError(name, "must be a list of 1..250 gain sets");
    std::vector<Gains> out;
    for (size_t i = 0; i < raw->array->size(); ++i) {
        const json::Value& g = (*raw->array)[i];
        std::string where = name + "[" + std::to_string(i) + "]";
        std::vector<const json::Value*> vals;
        Gains gain;
        if (g.kind == json::Kind::Dict) {
            for (const auto& kv : *g.object) vals.push_back(&kv.second);
            for (const auto* v : vals) checked_number(v, where, 0.0, max_gain);
            for (const auto& kv : *g.object)
                if (kv.first != "kp" && kv.first != "ki" && kv.first != "kd")
                    throw ConfigError(where, "unknown gain key(s) ['" + kv.first + "']");
            if (const auto* v = g.find("kp")) gain.kp = v->number;
            if (const auto* v = g.find("ki")) gain.ki = v->number;
            if (const auto* v = g.find("kd")) gain.kd = v->number;
        } else if (g.kind == json::Kind::List) {
            for (const auto& v : *g.array) checked_number(&v, where, 0.0, max_gain);
            if (g.array->size() == 2) gain = Gains{(*g.array)[0].number, 0.0, (*g.array)[1].number};
            else if (g.array->size() == 3) gain = Gains{(*g.array)[0].number, (*g.array)[1].number, (*g.array)[2].number};
            else throw ConfigError(where, "expected [kp, kd] or [kp, ki, kd], got " + json::dump(g).substr(0, 80));
        } else {
            throw ConfigError(where, "expected a gain list or object, got " + json::dump(g).substr(0, 80));
        }
        if (0.0 < gain.ki && gain.ki < 1e-6)
            throw ConfigError(where + ".ki", "ki must be 0 or at least 1e-06, got " + repr(gain.ki));
        (void)pid;
        out.push_back(gain);
    }
    return out;
}
}  // namespace

ServoConfig parse_configure(const json::Value& body, const RobotLimits& lim, const Mechanics& m,
                            double sensor_period_s, double servo_dt_s) {
    static const std::set<std::string> known = {
        "machine_pid", "human_pd", "derivative_time_constant_s", "bumpless_time_constant_s",
        "tracking_time_constant_s", "dp_max_n", "human_torque_limit_nm", "torque_min_nm", "torque_max_nm",
        "pressure_baseline_n", "link_timeout_s", "max_ack_lag_s", "angle_min_deg", "angle_max_deg",
        "velocity_limit_deg_s"};
    for (const auto& kv : *body.object)
        if (!known.count(kv.first)) {
            std::string list;
            for (const auto& k : known) list += (list.empty() ? "'" : ", '") + k + "'";
            throw ConfigError(kv.first.substr(0, 40), "unknown field (expected one of [" + list + "])");
        }
    ServoConfig c;
    c.machine_pid = parse_bank(body, "machine_pid", true, lim.max_gain);
    c.human_pd = parse_bank(body, "human_pd", false, lim.max_gain);
    const double motor = m.torque_limit_nm, inf = HUGE_VAL;
    auto num = [&](const char* name, double deflt, double lo, double hi) {
        const json::Value* v = body.find(name);
        json::Value d = json::Value::make_number(deflt);
        return checked_number(v ? v : &d, name, lo, hi);
    };
    auto required = [&](const char* name, double lo, double hi) {
        const json::Value* v = body.find(name);
        if (!v) throw ConfigError(name, "missing (a required field)");
        return checked_number(v, name, lo, hi);
    };
    c.derivative_time_constant_s = num("derivative_time_constant_s", 0.01, 0.0, 1.0);
    c.bumpless_time_constant_s = num("bumpless_time_constant_s", 0.05, 0.0, 10.0);
    c.human_torque_limit_nm = num("human_torque_limit_nm", 30.0, 1e-9, motor);
    c.pressure_baseline_n = num("pressure_baseline_n", 20.0, 0.0, 1e4);
    c.link_timeout_s = num("link_timeout_s", lim.link_timeout_s, 1e-3, lim.link_timeout_s);
    c.max_ack_lag_s = num("max_ack_lag_s", lim.max_ack_lag_s, sensor_period_s, lim.max_ack_lag_s);
    double velocity = num("velocity_limit_deg_s", lim.speed_limit_deg_s, 1e-3, lim.speed_limit_deg_s);
    double tmax = num("torque_max_nm", lim.torque_max_nm, 1e-9, inf);
    double tmin = num("torque_min_nm", lim.torque_min_nm, -inf, -1e-9);
    double amin = num("angle_min_deg", lim.angle_min_deg, lim.angle_min_deg, lim.angle_max_deg);
    double amax = num("angle_max_deg", lim.angle_max_deg, lim.angle_min_deg, lim.angle_max_deg);
    c.dp_max_n = required("dp_max_n", 1e-9, 1.7976931348623157e308);
    c.tracking_time_constant_s = required("tracking_time_constant_s", 1e-9, 1.7976931348623157e308);
    if (tmax > lim.torque_max_nm || tmin < lim.torque_min_nm) {
        std::string beyond = std::max(tmax, -tmin) > motor
                                 ? "exceed the motor limit " + fmt_g(motor) + " N m"
                                 : "exceed the robot's limits " + fmt_g(lim.torque_min_nm) + " .. " + fmt_g(lim.torque_max_nm) + " N m";
        throw ConfigError(tmax > lim.torque_max_nm ? "torque_max_nm" : "torque_min_nm",
                          "torque caps " + fmt_g(tmin) + " .. " + fmt_g(tmax) + " N m " + beyond);
    }
    if (amin >= amax) throw ConfigError("angle_min_deg", "angle_min_deg must be below angle_max_deg");
    c.torque_min_nm = tmin;
    c.torque_max_nm = tmax;
    c.motor_limit_nm = motor;
    c.ref_lo_rad = std::max(m.angle_min_rad, radians(amin));
    c.ref_hi_rad = std::min(m.angle_max_rad, radians(amax));
    c.reference_rate_limit_rad_s = radians(std::min(lim.reference_rate_limit_deg_s, velocity));
    c.speed_limit_rad_s = radians(velocity);
    c.servo_dt_s = servo_dt_s;
    c.decimation = static_cast<int>(std::lround(sensor_period_s / servo_dt_s));
    c.sensor_period_s = sensor_period_s;
    return c;
}

}  // namespace dammrl
