// dammrl-robot-sim: the simulated robot, served by the C++ robot end (`workbench robot-sim --end cpp`).
//
// Same options and behaviour as the Python `workbench robot-sim` (workbench/robot/server.py):
// the pedal and subject (sim/pedal.cpp) are the hardware behind RobotEnd's tick(); this loop
// paces them at --speed times real time, elastic faster than real time unless --strict-timing.
#include <signal.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <iostream>
#include <sstream>
#include <thread>

#include "dammrl/robot_end.hpp"
#include "pedal.hpp"

using namespace dammrl;

namespace {

constexpr int kExitUsage = 2;        // workbench/exit_codes.py USAGE (a bad option or input, as the CLI reports it)

struct Fault {
    std::string kind;
    double at_s = 0;
    std::string arg;
};

struct Options {
    int port = -1;
    std::string host = "127.0.0.1", limits, key_file, model, trace;
    double speed = 1.0;
    long seed = 0;
    int sessions = 0;
    double link_timeout = -1;
    bool strict = false;
    double stop_linger = 0.5;
    std::vector<Fault> faults;
};

[[noreturn]] void usage_error(const std::string& msg) {
    std::fprintf(stderr, "workbench robot-sim: error: %s\n", msg.c_str());
    std::exit(kExitUsage);
}

double to_number(const std::string& s, const std::string& what) {
    char* end = nullptr;
    double x = std::strtod(s.c_str(), &end);
    if (s.empty() || *end != '\0') usage_error("argument " + what + ": invalid float value: '" + s + "'");
    return x;
}

const char* kFaultKinds[] = {"stall", "malformed", "garbage", "oversized", "nan", "out_of_order", "freeze", "deadman",
                             "disconnect"};
const char* kSensorFields[] = {"time_s", "angle_rad", "front_pressure_n", "back_pressure_n", "motor_torque_nm",
                               "machine_torque_nm", "human_pd_torque_nm"};

Fault parse_fault(const std::string& spec) {
    size_t at = spec.find('@');
    if (at == std::string::npos) usage_error("column 'fault': fault '" + spec + "' must look like KIND@TIME[:ARG]");
    Fault f;
    f.kind = spec.substr(0, at);
    std::string rest = spec.substr(at + 1);
    size_t colon = rest.find(':');
    std::string t = rest.substr(0, colon);
    if (colon != std::string::npos) f.arg = rest.substr(colon + 1);
    char* end = nullptr;
    f.at_s = std::strtod(t.c_str(), &end);
    if (t.empty() || *end != '\0') usage_error("column 'fault': fault '" + spec + "': time '" + t + "' is not a number");
    if (std::find_if(std::begin(kFaultKinds), std::end(kFaultKinds), [&](const char* k) { return f.kind == k; }) ==
        std::end(kFaultKinds))
        usage_error("column 'fault': unknown fault '" + f.kind +
                    "' (expected one of stall, malformed, garbage, oversized, nan, out_of_order, freeze, deadman, disconnect)");
    if (!std::isfinite(f.at_s) || f.at_s < 0) usage_error("column 'fault': fault time must be >= 0 s");
    if (f.kind == "nan" && !f.arg.empty() &&
        std::find_if(std::begin(kSensorFields), std::end(kSensorFields), [&](const char* k) { return f.arg == k; }) ==
            std::end(kSensorFields))
        usage_error("column 'fault': nan fault field must be one of time_s, angle_rad, front_pressure_n, back_pressure_n, "
                    "motor_torque_nm, machine_torque_nm, human_pd_torque_nm, got '" + f.arg + "'");
    if ((f.kind == "stall" || f.kind == "malformed" || f.kind == "out_of_order") && !f.arg.empty()) {
        char* e2 = nullptr;
        double v = std::strtod(f.arg.c_str(), &e2);
        if (*e2 != '\0') usage_error("column 'fault': " + f.kind + " fault argument must be a number, got '" + f.arg + "'");
        if (!std::isfinite(v) || v <= 0) usage_error("column 'fault': " + f.kind + " fault argument must be > 0");
    }
    return f;
}

Options parse_args(int argc, char** argv) {
    Options o;
    for (int i = 1; i < argc; ++i) {
        std::string a = argv[i], v;
        size_t eq = a.find('=');
        bool inline_value = a.rfind("--", 0) == 0 && eq != std::string::npos;
        if (inline_value) { v = a.substr(eq + 1); a = a.substr(0, eq); }
        auto value = [&]() -> std::string {
            if (inline_value) return v;
            if (i + 1 >= argc) usage_error("argument " + a + ": expected one argument");
            return argv[++i];
        };
        if (a == "--port") o.port = static_cast<int>(to_number(value(), "--port"));
        else if (a == "--host") o.host = value();
        else if (a == "--limits") o.limits = value();
        else if (a == "--key-file") o.key_file = value();
        else if (a == "--model") o.model = value();
        else if (a == "--speed") o.speed = to_number(value(), "--speed");
        else if (a == "--seed") o.seed = static_cast<long>(to_number(value(), "--seed"));
        else if (a == "--sessions") o.sessions = static_cast<int>(to_number(value(), "--sessions"));
        else if (a == "--link-timeout") o.link_timeout = to_number(value(), "--link-timeout");
        else if (a == "--strict-timing") o.strict = true;
        else if (a == "--fault") o.faults.push_back(parse_fault(value()));
        else if (a == "--trace") o.trace = value();
        else if (a == "--stop-linger") o.stop_linger = to_number(value(), "--stop-linger");
        else if (a == "--lsl" || a == "--workspace")
            usage_error("argument " + a + ": not supported by the C++ robot end (use --end python)");
        else usage_error("unrecognized arguments: " + a);
    }
    if (o.port < 0) usage_error("the following arguments are required: --port");
    if (o.port > 65535) usage_error("column 'port': port must be in 0..65535");
    if (!(o.speed > 0 && o.speed <= 1000)) usage_error("column 'speed': speed must be in (0, 1000]");
    if (o.sessions < 0 || (o.sessions == 0 && std::find(argv, argv + argc, std::string("--sessions")) != argv + argc))
        usage_error("column 'sessions': must be >= 1");
    std::stable_sort(o.faults.begin(), o.faults.end(), [](const Fault& a, const Fault& b) { return a.at_s < b.at_s; });
    return o;
}

std::optional<std::string> load_key(const std::string& path) {
    std::string key;
    std::string where;
    if (!path.empty()) {
        struct stat st {};
        std::ifstream in(path, std::ios::binary);
        if (::stat(path.c_str(), &st) != 0 || !in) usage_error(path + ": cannot read the session key");
        if (st.st_mode & (S_IRWXG | S_IRWXO)) usage_error(path + ": the session key file is accessible by other users (chmod 600 it)");
        std::stringstream ss;
        ss << in.rdbuf();
        key = ss.str();
        where = path;
    } else {
        const char* env = std::getenv("DAMMRL_ROBOT_KEY");
        if (!env || !*env) return std::nullopt;
        key = env;
        where = "DAMMRL_ROBOT_KEY";
    }
    size_t a = key.find_first_not_of(" \t\r\n\v\f"), b = key.find_last_not_of(" \t\r\n\v\f");
    key = a == std::string::npos ? std::string() : key.substr(a, b - a + 1);
    if (key.size() < proto::kMinKeyBytes)
        usage_error("the session key in " + where + " has " + std::to_string(key.size()) + " bytes; at least 16 are needed");
    return key;
}

bool is_loopback_host(const std::string& h) {
    return h == "localhost" || h == "::1" || h.rfind("127.", 0) == 0;
}

std::atomic<RobotEnd*> g_end{nullptr};
void on_usr1(int) {
    if (RobotEnd* e = g_end.load()) e->operator_reset();
}

// Robot time paced against the wall clock; shared with the link thread's arrival mapping.
struct Clock {
    double period_s, speed;
    std::atomic<double> wall0{0};
    std::atomic<int64_t> k_wait{0};
    std::atomic<bool> following{false};
    double due(int64_t k) const { return wall0.load() + static_cast<double>(k) * period_s / speed; }
    void resync(int64_t k, double wall) { wall0.store(wall - static_cast<double>(k) * period_s / speed); }
    double arrival() const {
        double t_k = static_cast<double>(k_wait.load()) * period_s;
        if (following.load()) return t_k;
        double rt = (RobotEnd::now_s() - wall0.load()) * speed;
        return std::min(std::max(rt, t_k), t_k + period_s);
    }
};

void sleep_until(double wall) {
    double left = wall - RobotEnd::now_s();
    if (left > 0) std::this_thread::sleep_for(std::chrono::duration<double>(left));
}

void write_trace_header(std::ofstream& tr, int index, long seed, const ServoConfig& c) {
    json::Value h = json::Value::make_object();
    h.set("session", json::Value::make_number(index));
    h.set("seed", json::Value::make_number(static_cast<double>(seed)));
    auto bank = [](const std::vector<Gains>& g) {
        json::Value a = json::Value::make_array();
        for (const Gains& x : g) {
            json::Value e = json::Value::make_array();
            e.push(json::Value::make_number(x.kp));
            e.push(json::Value::make_number(x.ki));
            e.push(json::Value::make_number(x.kd));
            a.push(e);
        }
        return a;
    };
    h.set("machine_pid", bank(c.machine_pid));
    h.set("human_pd", bank(c.human_pd));
    const std::pair<const char*, double> nums[] = {
        {"derivative_time_constant_s", c.derivative_time_constant_s}, {"bumpless_time_constant_s", c.bumpless_time_constant_s},
        {"tracking_time_constant_s", c.tracking_time_constant_s}, {"human_torque_limit_nm", c.human_torque_limit_nm},
        {"torque_min_nm", c.torque_min_nm}, {"torque_max_nm", c.torque_max_nm}, {"pressure_baseline_n", c.pressure_baseline_n},
        {"dp_max_n", c.dp_max_n}, {"angle_min_rad", c.ref_lo_rad}, {"angle_max_rad", c.ref_hi_rad},
        {"reference_rate_limit_rad_s", c.reference_rate_limit_rad_s}};
    for (const auto& n : nums) h.set(n.first, json::Value::make_number(n.second));
    tr << json::dump(h) << "\n";
}

void write_trace_command(std::ofstream& tr, const AppliedRecord& r) {
    const ServoCommand& c = r.cmd;
    char buf[512];
    std::snprintf(buf, sizeof buf,
                  "{\"servo_index\":%lld,\"seq\":%u,\"enable\":%d,\"mode\":%d,\"indicator\":%d,\"machine_index\":%d,"
                  "\"human_index\":%d,\"ref_time_s\":%.17g,\"ref_angle_rad\":%.17g,\"ref_velocity_rad_s\":%.17g,"
                  "\"ref_acceleration_rad_s2\":%.17g,\"torque_nm\":%.17g}\n",
                  static_cast<long long>(r.servo_index), r.seq, c.enable ? 1 : 0, c.mode, c.indicator, c.machine_index,
                  c.human_index, c.ref_time_s, c.ref_angle_rad, c.ref_velocity_rad_s, c.ref_acceleration_rad_s2,
                  c.torque_nm);
    tr << buf;
}

void write_trace_sample(std::ofstream& tr, const proto::SensorPayload& p) {
    char buf[512];
    std::snprintf(buf, sizeof buf,
                  "{\"sample_time_s\":%.17g,\"angle_rad\":%.17g,\"front_pressure_n\":%.17g,\"back_pressure_n\":%.17g,"
                  "\"motor_torque_nm\":%.17g,\"machine_torque_nm\":%.17g,\"human_pd_torque_nm\":%.17g,\"status\":%d,"
                  "\"indicator\":%d,\"command_seq\":%u}\n",
                  p.time_s, p.angle_rad, p.front_pressure_n, p.back_pressure_n, p.motor_torque_nm, p.machine_torque_nm,
                  p.human_pd_torque_nm, p.status, p.indicator, p.command_seq);
    tr << buf;
}

// Serve one configured session: pace the pedal and the servo until the link ends the session.
void run_session(RobotEnd& end, const Options& o, const sim::Subject& subject, Clock& clock, int index,
                 std::ofstream* trace) {
    const ServoConfig& cfg = *end.config();
    const double dt = cfg.servo_dt_s;
    const int dec = cfg.decimation;
    sim::Pedal pedal(subject, dt, cfg.pressure_baseline_n, static_cast<uint64_t>(o.seed + index));
    if (trace) write_trace_header(*trace, index, o.seed + index, cfg);
    std::vector<Fault> due(o.faults.begin(), o.faults.end());
    bool injected = false;
    const bool elastic = !o.strict && o.speed > 1.0;
    const int64_t max_lead = std::max<int64_t>(0, std::lround(0.01 / cfg.sensor_period_s));
    int64_t n = 0, k = 0;
    auto servo = [&]() {
        Tick t = end.tick(pedal.sensors(), static_cast<double>(n) * dt);
        if (!t.session_active) return false;
        pedal.step(t.motor_torque_nm, t.indicator);
        ++n;
        if (trace && t.sample_published) write_trace_sample(*trace, t.sample);
        if (trace) {
            AppliedRecord r;
            while (end.pop_applied(r)) write_trace_command(*trace, r);
        }
        return true;
    };
    clock.resync(0, RobotEnd::now_s());
    clock.k_wait.store(0);
    if (!servo()) return;
    for (;;) {
        double target = clock.due(k + 1);
        while (RobotEnd::now_s() < target && end.session_active())
            sleep_until(std::min(target, RobotEnd::now_s() + 0.002));
        if (!end.session_active()) return;
        // elastic: never more than max_lead samples ahead of the acknowledgements (before the first one too:
        // a controller's first decision may take longer than many samples at 20x)
        if (elastic && !end.stopped() && !injected) {
            bool waited = false;
            clock.following.store(true);
            while (k - end.acked_sample() > max_lead && !end.stopped() && end.session_active()) {
                if (RobotEnd::now_s() - end.last_command_wall_s() > end.link_timeout_s()) break;
                waited = true;
                std::this_thread::sleep_for(std::chrono::microseconds(200));
            }
            clock.following.store(false);
            if (waited) clock.resync(k + 1, RobotEnd::now_s());
        }
        double now = RobotEnd::now_s();
        if (now - clock.due(k + 1) > 0.05) clock.resync(k + 1, now);
        for (int j = 1; j < dec; ++j)
            if (!servo()) return;
        ++k;
        clock.k_wait.store(k);
        while (!due.empty() && due.front().at_s <= static_cast<double>(k) * cfg.sensor_period_s + 1e-9) {
            Fault f = due.front();
            due.erase(due.begin());
            injected = true;
            std::fprintf(stderr, "robot-sim: injecting fault %s at t = %.2f s (monotonic %.6f s)\n", f.kind.c_str(),
                         static_cast<double>(k) * cfg.sensor_period_s, RobotEnd::now_s());
            std::fflush(stderr);
            double number = f.arg.empty() ? 0.0 : std::strtod(f.arg.c_str(), nullptr);
            LinkFaultRequest req;
            req.before_k = k;                          // sample k is published by the servo() below
            if (f.kind == "stall") {
                req.kind = LinkFault::Stall;
                req.number = f.arg.empty() ? 2.0 : number;
                end.inject(req);
                std::this_thread::sleep_for(std::chrono::duration<double>(req.number));
                clock.resync(k, RobotEnd::now_s());
                continue;
            }
            if (f.kind == "deadman") { pedal.deadman = false; continue; }
            if (f.kind == "malformed") { req.kind = LinkFault::Malformed; req.number = f.arg.empty() ? 3 : number; }
            else if (f.kind == "garbage") req.kind = LinkFault::Garbage;
            else if (f.kind == "oversized") req.kind = LinkFault::Oversized;
            else if (f.kind == "out_of_order") { req.kind = LinkFault::OutOfOrder; req.number = f.arg.empty() ? 5 : number; }
            else if (f.kind == "freeze") req.kind = LinkFault::Freeze;
            else if (f.kind == "disconnect") req.kind = LinkFault::Disconnect;
            else if (f.kind == "nan") {
                req.kind = LinkFault::Nan;
                std::string field = f.arg.empty() ? "angle_rad" : f.arg;
                for (int i = 0; i < 7; ++i) if (field == kSensorFields[i]) req.field = i;
            }
            end.inject(req);
        }
        if (!servo()) return;
    }
}

}  // namespace

int main(int argc, char** argv) {
    Options o = parse_args(argc, argv);
    sim::Subject subject;
    RobotEndOptions ro;
    try {
        if (!o.model.empty()) subject = sim::Subject::load(o.model);
        ro.mechanics = subject.mechanics();
        ro.limits = o.limits.empty() ? RobotLimits::for_mechanics(ro.mechanics) : RobotLimits::load(o.limits, ro.mechanics);
        if (o.link_timeout >= 0) ro.limits.link_timeout_s = o.link_timeout;
        ro.limits.validate(ro.mechanics);
    } catch (const ConfigError& e) {
        usage_error(e.what());
    }
    ro.key = load_key(o.key_file);
    if (!ro.key && !is_loopback_host(o.host))
        usage_error("column 'key': listening on " + o.host + " is not on loopback: it needs the shared session key "
                    "(--key-file or the DAMMRL_ROBOT_KEY environment variable)");
    ro.host = o.host;
    ro.subject = subject.name;
    ro.speed = o.speed;
    ro.trace = !o.trace.empty();
    ro.stop_linger_s = o.stop_linger;
    ro.log = [](const std::string& m) { std::fprintf(stderr, "%s\n", m.c_str()); std::fflush(stderr); };
    Clock clock{ro.sensor_period_s, o.speed};
    ro.arrival_time_s = [&clock] { return clock.arrival(); };
    RobotEnd end(ro);
    int port = 0;
    try {
        port = end.bind(o.port);
    } catch (const std::exception& e) {
        usage_error(std::string("column 'port': ") + e.what());
    }
    std::ofstream trace;
    if (!o.trace.empty()) {
        trace.open(o.trace);
        if (!trace) usage_error("cannot write the trace file " + o.trace);
    }
    g_end.store(&end);
    struct sigaction sa {};
    sa.sa_handler = on_usr1;
    sigemptyset(&sa.sa_mask);
    sa.sa_flags = SA_RESTART;
    sigaction(SIGUSR1, &sa, nullptr);
    std::string host = (o.host.empty() || o.host == "0.0.0.0") ? "127.0.0.1" : o.host;
    std::string url = host.find(':') != std::string::npos ? "tcp://[" + host + "]:" + std::to_string(port)
                                                          : "tcp://" + host + ":" + std::to_string(port);
    std::printf("robot-sim: listening on %s (speed %gx, subject '%s', %zu fault(s), %s, C++ robot end)\n", url.c_str(),
                o.speed, subject.name.c_str(), o.faults.size(), ro.key ? "authenticated" : "no key, loopback only");
    std::fflush(stdout);
    end.start(o.sessions);
    std::atomic<bool> link_done{false};
    std::thread waiter([&] { end.join(); link_done.store(true); });
    int64_t gen_seen = 0;
    int index = 0;
    while (!link_done.load()) {
        int64_t g = end.session_generation();
        if (g != gen_seen && end.session_active()) {
            gen_seen = g;
            run_session(end, o, subject, clock, index, trace.is_open() ? &trace : nullptr);
            if (trace.is_open()) trace.flush();
            ++index;
            continue;
        }
        std::this_thread::sleep_for(std::chrono::milliseconds(1));   // no session: the drive stays off
    }
    waiter.join();
    g_end.store(nullptr);
    return end.join();
}
