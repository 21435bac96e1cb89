// Unit tests of the robot end: JSON strictness, CONFIGURE validation against the hard limits,
// the limits file, the PID bank against hand-computed values, and the second-order hold.
// Usage: test_robot_end TESTS_DIR
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <unistd.h>
#include <string>

#include "dammrl/limits.hpp"
#include "dammrl/servo.hpp"

#include "check.hpp"

using namespace dammrl;

namespace {
using testing::check;
using testing::failures;
bool close(double a, double b, double tol = 1e-12) { return std::fabs(a - b) <= tol; }

std::string refused_field(const std::string& body_text) {
    Mechanics m;
    RobotLimits lim = RobotLimits::for_mechanics(m);
    try {
        parse_configure(json::parse(body_text), lim, m, 0.01, 1e-3);
    } catch (const ConfigError& e) {
        return e.field;
    }
    return "";
}

const std::string kBanks = R"("machine_pid": [[12, 1.2, 12], [6, 0.6, 6]], "human_pd": [[5, 0.1]])";
const std::string kNew = R"("dp_max_n": 50.0, "tracking_time_constant_s": 0.1)";

void test_json() {
    bool refused = false;
    try { json::parse(R"({"a": NaN})"); } catch (const json::ParseError&) { refused = true; }
    check(refused, "NaN is refused");
    refused = false;
    try { json::parse(R"({"a": 1} x)"); } catch (const json::ParseError&) { refused = true; }
    check(refused, "trailing data is refused");
    json::Value v = json::parse(R"({"a": 1, "a": 2, "b": "\u00e9\ud83d\ude00", "c": 1e999})");
    check(v.find("a")->number == 2, "duplicate keys keep the last (as Python)");
    check(v.find("b")->text == "\xc3\xa9\xf0\x9f\x98\x80", "escapes and surrogate pairs decode to UTF-8");
    check(std::isinf(v.find("c")->number), "1e999 is infinite (as Python's float), refused by the range checks");
    json::Value big = json::parse("{\"x\": " + std::string(400, '9') + "}");
    check(big.find("x")->kind == json::Kind::BigInt, "a 400-digit integer is kept as such");
    check(json::dump(json::parse(R"({"b": 50.0, "a": [0.1, 1e-05, 12, 1.5e+16]})")) ==
              R"({"a":[0.1,1e-05,12,1.5e+16],"b":50.0})", "dump writes sorted keys and Python's float repr");
    check(!json::valid_utf8("\xc0\x80") && !json::valid_utf8("\xed\xa0\x80") && json::valid_utf8("\xc3\xa9"),
          "overlong forms and surrogates are not UTF-8");
}

void test_configure() {
    check(refused_field("{" + kBanks + ", " + kNew + "}").empty(), "a valid CONFIGURE is accepted");
    check(refused_field("{" + kBanks + R"(, "tracking_time_constant_s": 0.1})") == "dp_max_n", "dp_max_n is required");
    check(refused_field("{" + kBanks + R"(, "dp_max_n": 50})") == "tracking_time_constant_s",
          "tracking_time_constant_s is required");
    check(refused_field("{" + kBanks + R"(, "dp_max_n": 0, "tracking_time_constant_s": 0.1})") == "dp_max_n",
          "dp_max_n must be > 0");
    check(refused_field("{" + kBanks + ", " + kNew + R"(, "link_timeout_s": )" + std::string(400, '1') + "}") ==
              "link_timeout_s", "a 400-digit integer is refused naming the field");
    check(refused_field("{" + kBanks + ", " + kNew + R"(, "torque_max_nm": 50})") == "torque_max_nm",
          "a torque cap beyond the robot's is refused");
    check(refused_field("{" + kBanks + ", " + kNew + R"(, "link_timeout_s": 0.5})") == "link_timeout_s",
          "a longer watchdog than the robot's is refused");
    check(refused_field("{" + kBanks + ", " + kNew + R"(, "angle_min_deg": -31})") == "angle_min_deg",
          "a range beyond the stops is refused");
    check(refused_field(R"({"machine_pid": [[12, 1e-308, 12]], "human_pd": [[5, 0.1]], )" + kNew + "}") ==
              "machine_pid[0].ki", "a tiny ki is refused");
    check(refused_field(R"({"machine_pid": [[1e9, 0, 0]], "human_pd": [[5, 0.1]], )" + kNew + "}") == "machine_pid[0]",
          "a gain beyond max_gain is refused");
    check(refused_field(R"({"machine_pid": [[1, "2", 3]], "human_pd": [[5, 0.1]], )" + kNew + "}") == "machine_pid[0]",
          "a string gain is refused");
    check(refused_field("{" + kBanks + ", " + kNew + R"(, "extra": 1})") == "extra", "unknown fields are refused");
    check(refused_field("{" + kBanks + ", " + kNew + R"(, "velocity_limit_deg_s": true})") == "velocity_limit_deg_s",
          "a bool is no number");
}

void test_limits_file(const std::string& dir) {
    (void)dir;
    const char* tmp = std::getenv("TMPDIR");
    std::string path = std::string(tmp && *tmp ? tmp : "/tmp") + "/dammrl-limits-" + std::to_string(::getpid()) + ".toml";
    {
        std::ofstream f(path);
        f << "# robot limits\nschema = \"dammrl.robot_limits/1\"\ntorque_max_nm = 20.0  # tighter\nlink_timeout_s = 0.2\n";
    }
    Mechanics m;
    RobotLimits l = RobotLimits::load(path, m);
    check(l.torque_max_nm == 20.0 && l.link_timeout_s == 0.2 && l.angle_min_deg == -30.0 && l.torque_min_nm == -43.7,
          "a limits file tightens some limits; the rest are the pedal's");
    {
        std::ofstream f(path);
        f << "torque_max_nm = 50\n";
    }
    std::string field;
    try { RobotLimits::load(path, m); } catch (const ConfigError& e) { field = e.field; }
    check(field == "torque_max_nm", "a limit beyond the motor is refused naming it");
    {
        std::ofstream f(path);
        f << "max_speed = 5\n";
    }
    field.clear();
    try { RobotLimits::load(path, m); } catch (const ConfigError& e) { field = e.field; }
    check(field == "max_speed", "an unknown limit is refused naming it");
    std::remove(path.c_str());
}

void test_pid() {
    // kp 2, ki 10, kd 0.5, Tf 0.01, dt 0.001, limit 1, Tt 0.1; hand-computed first samples
    PidBank b({Gains{2, 10, 0.5}}, 1e-3, 0.01, 1.0, 0.05, 0.1);
    double u1 = b.step(0.1);          // deriv = 0.1/0.011 = 9.0909..; v = 0.2 + 0 + 4.5454.. > 1 -> u = 1
    check(close(u1, 1.0), "saturated output");
    // integ = 0.001 * (0.1 + (1/(10*0.1)) * (1 - 4.745454..)) = 0.001 * (0.1 - 3.745454..)
    double v1 = 0.2 + 0.5 * (0.1 / 0.011);
    double integ = 1e-3 * (0.1 + 1.0 * (1.0 - v1));
    double deriv2 = (0.01 / 0.011) * (0.1 / 0.011) + (1 / 0.011) * (0.0);
    double v2 = 2 * 0.1 + 10 * integ + 0.5 * deriv2;
    double u2 = b.step(0.1);
    check(close(u2, std::max(-1.0, std::min(1.0, v2))), "back-calculation anti-windup and the filtered derivative");
    // bumpless switching: the output does not jump at the switch
    PidBank s({Gains{2, 0, 0}, Gains{4, 0, 0}}, 1e-3, 0.01, 10.0, 0.05, 0.1);
    s.reset(0);
    double before = s.step(0.5);
    s.select(1);
    double after = s.step(0.5);
    check(close(before, 1.0) && close(after, 2.0 + (2.0 - 4.0) * 0.5 * 1.0), "bumpless switch offset");
}

void test_hold() {
    ServoConfig c;
    c.machine_pid = {Gains{10, 0, 0}};
    c.human_pd = {Gains{0, 0, 0}};
    c.ref_lo_rad = -0.5;
    c.ref_hi_rad = 0.6;
    c.reference_rate_limit_rad_s = 0;     // no slew limit: the hold alone
    c.torque_min_nm = -40;
    c.torque_max_nm = 40;
    Servo servo(c);
    ServoCommand cmd;
    cmd.enable = true;
    cmd.ref_time_s = 1.0;
    cmd.ref_angle_rad = 0.1;
    cmd.ref_velocity_rad_s = 0.2;
    cmd.ref_acceleration_rad_s2 = 0.4;
    ServoOutput o = servo.step(cmd, 1.1, 0.0, 0.0);     // r = 0.1 + 0.1 * (0.2 + 0.5 * 0.1 * 0.4) = 0.122
    check(close(o.machine_nm, 10 * 0.122), "second-order hold of the reference");
    o = servo.step(cmd, 3.0, 0.0, 0.0);                 // held at 0.5 s: r = 0.1 + 0.5 * (0.2 + 0.1) = 0.25
    check(close(o.machine_nm, 10 * 0.25), "the hold stops extrapolating after 0.5 s");
    cmd.ref_angle_rad = 5.0;
    o = servo.step(cmd, 1.0, 0.0, 0.0);
    check(close(o.machine_nm, 10 * 0.6), "the reference is clamped into the range");
    cmd.enable = false;
    o = servo.step(cmd, 1.0, 0.0, 0.0);
    check(o.motor_nm == 0.0, "drive off: no torque");
    cmd.enable = true;
    cmd.mode = proto::MODE_TORQUE;
    cmd.torque_nm = NAN;
    o = servo.step(cmd, 1.0, 0.0, 0.0);
    check(o.motor_nm == 0.0 && servo.fault == ServoFault::NonFiniteTorque, "a NaN torque is a fault and 0 N m");
}
}  // namespace

int main(int argc, char** argv) {
    test_json();
    test_configure();
    test_limits_file(argc > 1 ? argv[1] : ".");
    test_pid();
    test_hold();
    std::printf("{\"failures\": %d}\n", failures);
    return failures ? 1 : 0;
}
