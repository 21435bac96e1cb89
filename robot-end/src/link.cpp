// The link side of RobotEnd: listening, the handshake, CONFIGURE validation, the command checks,
// the watchdogs, STOP/BYE and the latched protective stop. Runs on its own thread; talks to the
// tick only through the rings and atomics of RobotEnd. workbench/robot/server.py is the reference.
#include <arpa/inet.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <openssl/rand.h>
#include <poll.h>
#include <sys/socket.h>
#include <unistd.h>

#include <chrono>
#include <cmath>
#include <cstring>
#include <deque>
#include <stdexcept>
#include <unordered_map>

#include "dammrl/robot_end.hpp"

namespace dammrl {

namespace {

constexpr double kPi = 3.14159265358979323846;
double degrees(double r) { return r * (180.0 / kPi); }
double radians(double d) { return d * (kPi / 180.0); }

struct LinkClosed : std::runtime_error { using std::runtime_error::runtime_error; };

std::string fmt(const char* f, double x) {
    char buf[64];
    std::snprintf(buf, sizeof buf, f, x);
    return buf;
}

bool is_loopback(const sockaddr_storage& a) {
    if (a.ss_family == AF_INET) {
        const auto* in = reinterpret_cast<const sockaddr_in*>(&a);
        return (ntohl(in->sin_addr.s_addr) >> 24) == 127;
    }
    if (a.ss_family == AF_INET6) {
        const auto* in6 = reinterpret_cast<const sockaddr_in6*>(&a);
        if (IN6_IS_ADDR_LOOPBACK(&in6->sin6_addr)) return true;
        if (IN6_IS_ADDR_V4MAPPED(&in6->sin6_addr)) return in6->sin6_addr.s6_addr[12] == 127;
    }
    return false;
}

json::Value num(double x) { return json::Value::make_number(x); }
json::Value str(const std::string& s) { return json::Value::make_string(s); }
json::Value count(int64_t n) {
    json::Value v = json::Value::make_number(static_cast<double>(n));
    v.integer = true;
    return v;
}

}  // namespace

double RobotEnd::now_s() {
    using namespace std::chrono;
    return duration<double>(steady_clock::now().time_since_epoch()).count();
}

RobotEnd::RobotEnd(RobotEndOptions opt) : opt_(std::move(opt)) {}

RobotEnd::~RobotEnd() {
    stop();
    if (listen_fd_ >= 0) ::close(listen_fd_);
}

void RobotEnd::log(const std::string& msg) const {
    if (opt_.log) opt_.log(msg);
}

int RobotEnd::bind(int port) {
    if (listen_fd_ >= 0) return port;
    bool v6 = opt_.host.find(':') != std::string::npos;
    int fd = ::socket(v6 ? AF_INET6 : AF_INET, SOCK_STREAM, 0);
    if (fd < 0) throw std::runtime_error("cannot create a socket");
    int one = 1;
    ::setsockopt(fd, SOL_SOCKET, SO_REUSEADDR, &one, sizeof one);
    sockaddr_storage ss{};
    socklen_t len = 0;
    if (v6) {
        auto* a = reinterpret_cast<sockaddr_in6*>(&ss);
        a->sin6_family = AF_INET6;
        a->sin6_port = htons(static_cast<uint16_t>(port));
        if (::inet_pton(AF_INET6, opt_.host.c_str(), &a->sin6_addr) != 1) { ::close(fd); throw std::runtime_error("bad host " + opt_.host); }
        len = sizeof(sockaddr_in6);
    } else {
        auto* a = reinterpret_cast<sockaddr_in*>(&ss);
        a->sin_family = AF_INET;
        a->sin_port = htons(static_cast<uint16_t>(port));
        std::string h = opt_.host == "localhost" ? "127.0.0.1" : opt_.host.empty() ? "0.0.0.0" : opt_.host;
        if (::inet_pton(AF_INET, h.c_str(), &a->sin_addr) != 1) { ::close(fd); throw std::runtime_error("bad host " + opt_.host); }
        len = sizeof(sockaddr_in);
    }
    if (::bind(fd, reinterpret_cast<sockaddr*>(&ss), len) != 0 || ::listen(fd, 1) != 0) {
        std::string why = std::strerror(errno);
        ::close(fd);
        throw std::runtime_error("cannot listen on " + opt_.host + ":" + std::to_string(port) + ": " + why);
    }
    sockaddr_storage bound{};
    socklen_t blen = sizeof bound;
    ::getsockname(fd, reinterpret_cast<sockaddr*>(&bound), &blen);
    listen_fd_ = fd;
    return ntohs(bound.ss_family == AF_INET6 ? reinterpret_cast<sockaddr_in6*>(&bound)->sin6_port
                                             : reinterpret_cast<sockaddr_in*>(&bound)->sin_port);
}

void RobotEnd::start(int sessions) {
    thread_ = std::thread([this, sessions] { serve(sessions); });
}

void RobotEnd::stop() {
    stopping_.store(true);
    if (thread_.joinable()) thread_.join();
}

int RobotEnd::join() {
    if (thread_.joinable()) thread_.join();
    if (reports_.empty()) return 1;
    return reports_.back().outcome == "finished" ? 0 : 3;
}

void RobotEnd::local_session(const ServoConfig& cfg) {
    auto p = std::make_unique<Prepared>();
    p->cfg = cfg;
    p->servo = Servo(p->cfg);
    stop_owner_.store(0);
    pending_.store(p.get(), std::memory_order_release);
    prepared_.push_back(std::move(p));
    active_.store(true, std::memory_order_release);
    gen_.fetch_add(1, std::memory_order_acq_rel);
}

bool RobotEnd::local_command(const ServoCommand& cmd, uint32_t seq, double arrival_s) {
    return commands_.push(CommandRecord{gen_.load(), arrival_s, seq, cmd});
}

bool RobotEnd::local_sample(SampleRecord& out) { return samples_.pop_into(out); }

void RobotEnd::operator_reset() { reset_request_.store(true); }

void RobotEnd::inject(const LinkFaultRequest& f) { faults_.push(f); }

bool RobotEnd::pop_applied(AppliedRecord& out) { return applied_.pop_into(out); }

void RobotEnd::take_reset() {
    if (!reset_request_.exchange(false)) return;
    std::string cause = latched_.load() ? latched_cause_ : std::string();
    if (!cause.empty()) log("robot-sim: operator reset of the protective stop (" + cause + ")");
    latched_.store(false);
    json::Value e = json::Value::make_object();
    e.set("event", str("operator_reset"));
    e.set("cause", cause.empty() ? json::Value() : str(cause));
    log("robot-sim-event: " + json::dump(e));
}

void RobotEnd::serve(int sessions) {
    int index = 0;
    while (!stopping_.load() && (sessions <= 0 || index < sessions)) {
        take_reset();
        pollfd p{listen_fd_, POLLIN, 0};
        if (::poll(&p, 1, 50) <= 0) continue;
        sockaddr_storage peer{};
        socklen_t plen = sizeof peer;
        int fd = ::accept(listen_fd_, reinterpret_cast<sockaddr*>(&peer), &plen);
        if (fd < 0) continue;
        take_reset();
        {
            json::Value e = json::Value::make_object();
            e.set("event", str("session_start"));
            e.set("index", count(index));
            log("robot-sim-event: " + json::dump(e));
        }
        if (!opt_.key && !is_loopback(peer)) {
            SessionReport r;
            r.outcome = "rejected";
            r.stop_cause = "peer is not on loopback and has no key";
            reports_.push_back(r);
            report_event(r, index);
            ::close(fd);
            ++index;
            continue;
        }
        int one = 1;
        ::setsockopt(fd, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
        serve_one(fd, index);
        ++index;
    }
}

// ---------------------------------------------------------------------------------------------
// One session
// ---------------------------------------------------------------------------------------------
struct RobotEnd::Session {
    RobotEnd& end;
    int fd;
    std::optional<proto::LinkAuth> auth;
    proto::Decoder decoder;
    uint32_t tx_seq = 0;
    SessionReport rep;
    // streaming state
    Prepared* prep = nullptr;
    int64_t gen = 0;
    std::unordered_map<uint32_t, int64_t> sample_seqs;
    std::deque<uint32_t> sample_order;
    std::optional<uint32_t> last_ack;
    double last_arrival = 0;
    std::string stop_cause;
    double stop_wall = 0;
    bool announced = false;
    bool closed = false;
    // faults
    int malformed_left = 0;
    int nan_field = -1;
    bool frozen = false;
    double frozen_front = 0, frozen_back = 0;
    std::deque<std::vector<uint8_t>> recent;

    Session(RobotEnd& e, int f) : end(e), fd(f), decoder(nullptr) {
        if (e.opt_.key) {
            auth.emplace(*e.opt_.key, true);
            decoder = proto::Decoder(&*auth);
        }
    }

    const proto::LinkAuth* tx_auth() const { return auth ? &*auth : nullptr; }

    void send_bytes(const std::vector<uint8_t>& data) {
        if (closed) throw LinkClosed("link already closed");
        size_t off = 0;
        double deadline = now_s() + 0.5;
        while (off < data.size()) {
            ssize_t n = ::send(fd, data.data() + off, data.size() - off, MSG_NOSIGNAL | MSG_DONTWAIT);
            if (n > 0) { off += static_cast<size_t>(n); continue; }
            if (n < 0 && (errno == EAGAIN || errno == EWOULDBLOCK || errno == EINTR)) {
                double left = deadline - now_s();
                if (left <= 0) throw LinkClosed("peer did not take " + std::to_string(data.size()) + " bytes within 0.5 s");
                pollfd p{fd, POLLOUT, 0};
                ::poll(&p, 1, static_cast<int>(left * 1000) + 1);
                continue;
            }
            throw LinkClosed(std::string("send failed: ") + std::strerror(errno));
        }
    }
    uint32_t next_seq() { return tx_seq++; }
    void send_json(int type, const json::Value& body) {
        send_bytes(proto::encode_json(type, next_seq(), body, tx_auth()));
    }
    // Wait up to timeout for bytes; the items they complete. Throws LinkClosed on EOF.
    std::vector<proto::Item> receive(double timeout_s) {
        if (closed) throw LinkClosed("link already closed");
        pollfd p{fd, POLLIN, 0};
        int r = ::poll(&p, 1, timeout_s > 0 ? static_cast<int>(std::ceil(timeout_s * 1000)) : 0);
        if (r <= 0) return {};
        uint8_t buf[65536];
        ssize_t n = ::recv(fd, buf, sizeof buf, MSG_DONTWAIT);
        if (n < 0) {
            if (errno == EAGAIN || errno == EWOULDBLOCK || errno == EINTR) return {};
            throw LinkClosed(std::string("connection failed: ") + std::strerror(errno));
        }
        if (n == 0) throw LinkClosed("connection closed by the peer (EOF)");
        return decoder.feed(buf, static_cast<size_t>(n));
    }
    [[noreturn]] void reject(const std::string& reason) {
        rep.outcome = "rejected";
        rep.stop_cause = reason;
        try {
            json::Value b = json::Value::make_object();
            b.set("reason", str(reason));
            send_json(proto::REJECT, b);
        } catch (const LinkClosed&) {
        }
        throw LinkClosed(reason);
    }
    json::Value await_json(int want, double timeout_s) {
        double deadline = now_s() + timeout_s;
        for (;;) {
            double left = deadline - now_s();
            if (left <= 0 || end.stopping_.load())
                throw LinkClosed(std::string("no ") + proto::type_name(want) + " within " + fmt_g(timeout_s) + " s");
            for (auto& it : receive(std::min(left, 0.2))) {
                if (it.kind == proto::Item::Rejected) {
                    rep.rejected.push_back(it.reason);
                    reject("handshake frame rejected: " + it.reason);
                }
                if (it.kind != proto::Item::Frame) continue;
                if (it.type == want) return it.body;
                if (proto::is_json_type(it.type) || it.type == proto::COMMAND || it.type == proto::SENSOR)
                    reject(std::string("expected ") + proto::type_name(want) + ", got " + proto::type_name(it.type));
            }
        }
    }

    std::unique_ptr<Prepared> handshake() {
        const RobotEndOptions& o = end.opt_;
        json::Value hello = await_json(proto::HELLO, 5.0);
        const json::Value* pr = hello.find("protocol");
        if (!pr || pr->kind != json::Kind::String || pr->text != proto::kProtocolName)
            reject("unknown protocol " + (pr ? json::dump(*pr).substr(0, 80) : std::string("None")) +
                   " (this robot speaks 'dammrl.robot')");
        const json::Value* vs = hello.find("versions");
        bool common = false;
        if (vs && vs->kind == json::Kind::List)
            for (const auto& v : *vs->array)
                if ((v.kind == json::Kind::Number && v.number == 1.0) || (v.kind == json::Kind::Bool && v.boolean))
                    common = true;
        if (!common)
            reject("no common protocol version: controller offers " +
                   (vs ? json::dump(*vs).substr(0, 80) : std::string("None")) + ", robot speaks [1]");
        if (end.latched_.load())
            reject("protective stop latched (" + end.latched_cause_.substr(0, 300) +
                   "): an operator must reset the robot first");
        json::Value w = json::Value::make_object();
        w.set("protocol", str(proto::kProtocolName));
        json::Value ver = num(1);
        ver.integer = true;
        w.set("version", ver);
        w.set("robot", str(o.robot_name));
        w.set("sensor_rate_hz", num(1.0 / o.sensor_period_s));
        w.set("servo_rate_hz", num(1.0 / o.servo_dt_s));
        w.set("speed", num(o.speed));
        json::Value modes = json::Value::make_array();
        modes.push(str("selection"));
        modes.push(str("torque"));
        w.set("modes", modes);
        json::Value mech = json::Value::make_object();
        mech.set("angle_min_deg", num(degrees(o.mechanics.angle_min_rad)));
        mech.set("angle_max_deg", num(degrees(o.mechanics.angle_max_rad)));
        mech.set("torque_limit_nm", num(o.mechanics.torque_limit_nm));
        w.set("mechanical", mech);
        w.set("limits", o.limits.welcome_json());
        w.set("authenticated", json::Value::make_bool(auth.has_value()));
        w.set("subject", str(o.subject.substr(0, 100)));
        if (auth) {
            unsigned char nonce[16];
            if (RAND_bytes(nonce, sizeof nonce) != 1) throw std::runtime_error("no random bytes for the nonce");
            auto f = auth->welcome_fields(std::string(reinterpret_cast<char*>(nonce), sizeof nonce));
            w.set("client_nonce", str(f.first));
            w.set("nonce", str(f.second));
        }
        send_json(proto::WELCOME, w);
        json::Value body = await_json(proto::CONFIGURE, 5.0);
        auto p = std::make_unique<Prepared>();
        try {
            p->cfg = parse_configure(body, o.limits, o.mechanics, o.sensor_period_s, o.servo_dt_s);
        } catch (const ConfigError& e) {
            reject(std::string("CONFIGURE refused: ") + std::string(e.what()).substr(0, 600));
        }
        p->servo = Servo(p->cfg);
        return p;
    }

    // -- streaming ---------------------------------------------------------------------------
    void robot_stop(const std::string& cause) {
        if (!stop_cause.empty()) return;
        int expected = 0;
        end.stop_owner_.compare_exchange_strong(expected, 1, std::memory_order_acq_rel);
        if (expected == 2) {           // the tick stopped first: its cause wins
            stop_cause = rt_cause();
        } else {
            stop_cause = cause;
        }
        stop_wall = now_s();
        rep.outcome = "protective_stop";
        rep.stop_cause = stop_cause;
        end.log("robot-sim: protective stop at t = " + fmt("%.2f", end.last_tick_s_.load()) + " s: " + stop_cause);
    }
    std::string rt_cause() const {
        const RtStop& r = end.rt_stop_;
        switch (r.code) {
            case StopCode::RangeOfMotion:
                return "range of motion: pedal at " + fmt("%.2f", degrees(r.a)) + " deg outside " + fmt_g(degrees(r.b)) +
                       " .. " + fmt_g(degrees(r.c)) + " deg at t = " + fmt("%.3f", r.t_s) + " s";
            case StopCode::SpeedLimit:
                return "speed limit: pedal at " + fmt("%.1f", degrees(r.a)) + " deg/s (heading for " +
                       fmt("%.1f", degrees(r.b)) + ") beyond " + fmt_g(degrees(r.c)) + " deg/s at t = " +
                       fmt("%.3f", r.t_s) + " s";
            case StopCode::ServoFault:
                return "servo fault at t = " + fmt("%.3f", r.t_s) + " s: " +
                       (r.a == 1 ? "non-finite reference" : "non-finite motor torque (sub-controller output)");
            case StopCode::Deadman: return "enable (dead-man) switch released";
            case StopCode::SensorFault: return "sensor self-test failed";
            default: return "protective stop";
        }
    }
    void announce() {
        if (end.stop_owner_.load() == 2 && stop_cause.empty()) robot_stop("");
        if (stop_cause.empty() || announced) return;
        announced = true;
        json::Value b = json::Value::make_object();
        b.set("cause", str(stop_cause));
        b.set("source", str("robot"));
        b.set("time_s", num(end.last_tick_s_.load()));
        try {
            send_json(proto::STOP, b);
        } catch (const LinkClosed&) {
        }
    }

    std::optional<std::string> check_command(const proto::CommandPayload& c, uint32_t seq, double arrival) const {
        const ServoConfig& cfg = prep->cfg;
        const RobotLimits& lim = end.opt_.limits;
        std::string head = "COMMAND seq " + std::to_string(seq) + ": ";
        if (c.mode == proto::MODE_SELECTION || c.enable) {
            if (c.machine_index >= cfg.machine_pid.size())
                return head + "machine_index " + std::to_string(c.machine_index) + " not configured";
            if (c.human_index >= static_cast<int>(cfg.human_pd.size()))
                return head + "human_index " + std::to_string(c.human_index) + " not configured";
        }
        if (c.enable && c.mode == proto::MODE_SELECTION) {
            const Gains& g = cfg.machine_pid[c.machine_index];
            if (!(c.machine_kp == g.kp && c.machine_ki == g.ki && c.machine_kd == g.kd))
                return head + "machine gains " + fmt_g(c.machine_kp) + ", " + fmt_g(c.machine_ki) + ", " +
                       fmt_g(c.machine_kd) + " differ from configured machine_pid[" + std::to_string(c.machine_index) + "]";
            Gains h = c.human_index >= 0 ? cfg.human_pd[static_cast<size_t>(c.human_index)] : Gains{};
            if (!(c.human_kp == h.kp && c.human_kd == h.kd))
                return head + "human gains " + fmt_g(c.human_kp) + ", " + fmt_g(c.human_kd) +
                       " differ from configured human_pd[" + std::to_string(c.human_index) + "]";
        }
        if (c.enable && c.mode == proto::MODE_TORQUE && !(cfg.torque_min_nm <= c.torque_nm && c.torque_nm <= cfg.torque_max_nm))
            return head + "torque " + fmt_g(c.torque_nm) + " N m outside the configured caps";
        if (!c.enable) return std::nullopt;
        double lead = c.ref_time_s - arrival;
        if (!(-lim.reference_age_s <= lead && lead <= lim.reference_lead_s))
            return head + "ref_time_s " + fmt("%.4g", c.ref_time_s) + " s is " + fmt("%+.4g", lead) +
                   " s from robot time " + fmt("%.3f", arrival) + " s (allowed " + fmt_g(-lim.reference_age_s) + " .. +" +
                   fmt_g(lim.reference_lead_s) + " s)";
        double rate = cfg.reference_rate_limit_rad_s;
        if (!(std::fabs(c.ref_velocity_rad_s) <= rate))
            return head + "ref_velocity_rad_s " + fmt("%.4g", c.ref_velocity_rad_s) +
                   " rad/s beyond the reference rate limit " + fmt_g(degrees(rate)) + " deg/s";
        if (!(std::fabs(c.ref_acceleration_rad_s2) <= radians(lim.reference_acceleration_limit_deg_s2)))
            return head + "ref_acceleration_rad_s2 " + fmt("%.4g", c.ref_acceleration_rad_s2) +
                   " rad/s^2 beyond the limit " + fmt_g(lim.reference_acceleration_limit_deg_s2) + " deg/s^2";
        return std::nullopt;
    }

    // Handle received items; true when the controller ended the session (BYE).
    bool take(std::vector<proto::Item>& items) {
        for (auto& it : items) {
            if (it.kind == proto::Item::Rejected) {
                rep.rejected.push_back(it.reason);
                robot_stop("frame from controller rejected: " + it.reason);
                if (it.fatal) {
                    announce();
                    throw LinkClosed(it.reason);
                }
                continue;
            }
            if (it.kind != proto::Item::Frame) continue;   // a gap: TCP delivers everything, the controller's business
            if (it.type == proto::COMMAND) {
                double now = now_s();
                end.last_cmd_wall_.store(now, std::memory_order_release);
                double arrival = end.opt_.arrival_time_s ? end.opt_.arrival_time_s() : end.last_tick_s_.load();
                if (arrival < last_arrival) arrival = last_arrival;
                last_arrival = arrival;
                auto why = check_command(it.command, it.seq, arrival);
                if (!why && !sample_seqs.count(it.command.sensor_seq_ack))
                    why = "COMMAND seq " + std::to_string(it.seq) + " acknowledges sensor seq " +
                          std::to_string(it.command.sensor_seq_ack) + ", which this robot did not send (recently)";
                if (why) {
                    rep.rejected.push_back(*why);
                    robot_stop("refused command: " + *why);
                    continue;
                }
                CommandRecord rec{gen, arrival, it.seq, servo_command(it.command)};
                if (!end.commands_.push(rec)) {
                    robot_stop("command queue full: the servo does not take commands");
                    continue;
                }
                last_ack = it.command.sensor_seq_ack;
                end.acked_k_.store(sample_seqs[*last_ack], std::memory_order_release);
            } else if (it.type == proto::HEARTBEAT) {
                if (!it.heartbeat.reply) {
                    uint8_t p[proto::kHeartbeatPayload];
                    proto::pack_heartbeat({it.heartbeat.time_s, true}, p);
                    send_bytes(proto::encode(proto::HEARTBEAT, next_seq(), p, sizeof p, tx_auth()));
                }
            } else if (it.type == proto::BYE) {
                rep.outcome = stop_cause.empty() ? "finished" : "protective_stop";
                json::Value b = json::Value::make_object();
                json::Value n = num(static_cast<double>(rep.samples_sent));
                n.integer = true;
                b.set("samples", n);
                send_json(proto::BYE, b);
                return true;
            } else if (it.type == proto::STOP) {
                const json::Value* c = it.body.find("cause");
                std::string cause = !c ? "?" : c->kind == json::Kind::String ? c->text : json::dump(*c);
                robot_stop("controller protective stop: " + cause);
                announced = true;            // the controller knows
            }
        }
        return false;
    }

    // Put one injected link fault on the link; true when it ended the session.
    bool apply_fault(const LinkFaultRequest& req) {
        switch (req.kind) {
            case LinkFault::Malformed: malformed_left = static_cast<int>(req.number); break;
            case LinkFault::Garbage: {
                static const char g[] = "\x00\x13garbage-bytes\xff\xfe";
                send_bytes(std::vector<uint8_t>(g, g + sizeof g - 1));
                break;
            }
            case LinkFault::Oversized: {
                std::vector<uint8_t> b = {'D', 'M', 1, proto::SENSOR, 0xEA, 0x60};
                uint32_t s = next_seq();
                for (int sh = 24; sh >= 0; sh -= 8) b.push_back(uint8_t(s >> sh));
                unsigned char junk[64];
                RAND_bytes(junk, sizeof junk);
                b.insert(b.end(), junk, junk + sizeof junk);
                send_bytes(b);
                break;
            }
            case LinkFault::Nan: nan_field = req.field; break;
            case LinkFault::OutOfOrder: {
                size_t n = static_cast<size_t>(req.number);
                if (recent.size() >= 2) {
                    size_t last = recent.size() - 1;                 // recent[-n-1:-1][:n]
                    size_t first = last >= n ? last - n : 0;
                    for (size_t i = first; i < last; ++i) send_bytes(recent[i]);
                }
                break;
            }
            case LinkFault::Freeze: frozen = true; frozen_front = NAN; break;
            case LinkFault::Disconnect: {
                linger l{1, 0};
                ::setsockopt(fd, SOL_SOCKET, SO_LINGER, &l, sizeof l);
                rep.outcome = "protective_stop";
                rep.stop_cause = "fault injection: connection reset";
                return true;
            }
            case LinkFault::Stall:
                std::this_thread::sleep_for(std::chrono::duration<double>(req.number));
                break;
        }
        return false;
    }

    void send_sample(const SampleRecord& r) {
        proto::SensorPayload p = r.payload;
        if (frozen) {
            if (std::isnan(frozen_front)) { frozen_front = p.front_pressure_n; frozen_back = p.back_pressure_n; }
            p.front_pressure_n = frozen_front;
            p.back_pressure_n = frozen_back;
        }
        if (nan_field >= 0) {
            double* f[] = {&p.time_s, &p.angle_rad, &p.front_pressure_n, &p.back_pressure_n, &p.motor_torque_nm,
                           &p.machine_torque_nm, &p.human_pd_torque_nm};
            *f[nan_field] = NAN;
            nan_field = -1;
        }
        uint8_t buf[proto::kSensorPayload];
        proto::pack_sensor(p, buf);
        uint32_t seq = next_seq();
        sample_seqs[seq] = r.k;
        sample_order.push_back(seq);
        if (sample_order.size() > 4096) {
            sample_seqs.erase(sample_order.front());
            sample_order.pop_front();
        }
        std::vector<uint8_t> data = proto::encode(proto::SENSOR, seq, buf, sizeof buf, tx_auth());
        if (malformed_left > 0) {
            --malformed_left;
            size_t at = data.size() - proto::kTrailerBytes - (auth ? proto::kTagBytes : 0);
            for (int i = 0; i < 4; ++i) data[at + static_cast<size_t>(i)] ^= uint8_t(0xDEADBEEFu >> (24 - 8 * i));
        } else {
            recent.push_back(data);
            if (recent.size() > 64) recent.pop_front();
        }
        send_bytes(data);
        ++rep.samples_sent;
        protections(r.k);
    }

    // Acknowledgement lag after sample k went out (the command watchdog runs on the wall clock in stream()).
    void protections(int64_t k) {
        if (!stop_cause.empty()) return;
        const ServoConfig& cfg = prep->cfg;
        double max_lag = cfg.max_ack_lag_s / cfg.sensor_period_s;
        if (last_ack) {
            auto it = sample_seqs.find(*last_ack);
            int64_t acked = it == sample_seqs.end() ? -1 : it->second;
            if (static_cast<double>(k - acked) > max_lag)
                robot_stop("controller lags: sample " + std::to_string(k) + " sent, last acknowledged " +
                           (it != sample_seqs.end() ? "sample " + std::to_string(acked) + " (" +
                                                          fmt("%.2f", static_cast<double>(k - acked) * cfg.sensor_period_s) + " s behind)"
                                                    : "frame seq " + std::to_string(*last_ack) + ", not a recent sample"));
        } else if (static_cast<double>(k) > max_lag) {
            robot_stop("no command acknowledged " + fmt("%.2f", static_cast<double>(k) * cfg.sensor_period_s) +
                       " s into the stream");
        }
    }

    void stream() {
        const ServoConfig& cfg = prep->cfg;
        for (;;) {
            if (end.stopping_.load()) return;
            auto items = receive(0.002);
            if (take(items)) return;
            for (;;) {
                // In sample order: the simulated robot queues a fault after it published the samples
                // before it, so a sample not yet in the ring comes after every queued fault.
                const SampleRecord* r = end.samples_.front();
                if (const LinkFaultRequest* f = end.faults_.front(); f && (!r || f->before_k <= r->k)) {
                    LinkFaultRequest req = *f;
                    end.faults_.pop();
                    if (apply_fault(req)) return;
                    continue;
                }
                if (!r) break;
                SampleRecord rec = *r;
                end.samples_.pop();
                if (rec.gen == gen) send_sample(rec);
            }
            double now = now_s();
            double last = end.last_cmd_wall_.load();
            if (stop_cause.empty() && now - last > cfg.link_timeout_s)
                robot_stop("command watchdog: nothing from the controller for " + fmt("%.3f", now - last) + " s");
            announce();
            if (!stop_cause.empty() && now - stop_wall > end.opt_.stop_linger_s) {
                rep.outcome = "protective_stop";
                return;
            }
        }
    }
};

void RobotEnd::serve_one(int fd, int index) {
    Session s(*this, fd);
    try {
        std::unique_ptr<Prepared> p = s.handshake();
        s.prep = p.get();
        stop_owner_.store(0);
        acked_k_.store(-1);
        last_cmd_wall_.store(now_s());
        link_timeout_.store(p->cfg.link_timeout_s);
        while (samples_.front()) samples_.pop();
        pending_.store(p.get(), std::memory_order_release);
        prepared_.push_back(std::move(p));
        s.gen = gen_.load() + 1;
        active_.store(true, std::memory_order_release);
        gen_.store(s.gen, std::memory_order_release);
        json::Value ready = json::Value::make_object();
        ready.set("start_time_s", num(0.0));
        s.send_json(proto::READY, ready);
        s.rep.configured = true;
        s.stream();
    } catch (const LinkClosed& e) {
        if (s.rep.outcome == "running") {
            s.rep.outcome = "link_lost";
            s.rep.stop_cause = std::string("link lost: ") + e.what();
        }
    } catch (const std::exception& e) {      // a fault of the robot's own: a protective stop; keep serving
        s.rep.outcome = "protective_stop";
        s.rep.stop_cause = std::string("robot fault: ") + e.what();
        log("robot-sim: " + s.rep.stop_cause);
        try {
            json::Value b = json::Value::make_object();
            b.set("cause", str(s.rep.stop_cause.substr(0, 400)));
            b.set("source", str("robot"));
            b.set("time_s", json::Value());
            s.send_json(proto::STOP, b);
        } catch (const std::exception&) {
        }
    }
    if (s.rep.configured) {
        int expected = 0;
        stop_owner_.compare_exchange_strong(expected, 1);   // the drive goes off with the session
        active_.store(false, std::memory_order_release);
        gen_.fetch_add(1, std::memory_order_acq_rel);
    }
    ::shutdown(fd, SHUT_RDWR);
    ::close(fd);
    s.closed = true;
    s.rep.commands_applied = applied_count_.exchange(0);
    if (s.rep.configured && (s.rep.outcome == "protective_stop" || s.rep.outcome == "link_lost") && !latched_.load()) {
        latched_cause_ = s.rep.stop_cause.empty() ? s.rep.outcome : s.rep.stop_cause;
        latched_.store(true);
    }
    log("robot-sim: session " + std::to_string(index) + " ended: " + s.rep.outcome +
        (s.rep.stop_cause.empty() ? "" : " (" + s.rep.stop_cause + ")") + "; " + std::to_string(s.rep.samples_sent) +
        " samples sent, " + std::to_string(s.rep.commands_applied) + " commands applied" +
        (latched_.load() ? "; protective stop latched until an operator reset" : ""));
    reports_.push_back(s.rep);
    report_event(s.rep, index);
}

void RobotEnd::report_event(const SessionReport& r, int index) const {
    json::Value e = json::Value::make_object();
    e.set("event", str("session_end"));
    e.set("index", count(index));
    e.set("outcome", str(r.outcome));
    e.set("stop_cause", r.stop_cause.empty() ? json::Value() : str(r.stop_cause));
    e.set("configured", json::Value::make_bool(r.configured));
    e.set("samples_sent", count(r.samples_sent));
    e.set("commands_applied", count(r.commands_applied));
    e.set("latched", latched_.load() ? str(latched_cause_) : json::Value());
    json::Value rejected = json::Value::make_array();
    for (const auto& why : r.rejected) rejected.push(str(why.substr(0, 300)));
    e.set("rejected", rejected);
    e.set("wall_end_s", num(now_s()));
    log("robot-sim-event: " + json::dump(e));
}

}  // namespace dammrl
