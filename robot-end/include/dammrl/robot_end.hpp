// The robot end of dammrl.robot/1: a real-time servo tick and a link that runs the protocol on its own thread.
//
//     dammrl::RobotEnd end(options);          // the robot's limits, key, rates
//     end.start(port);                        // the link thread: listens, serves sessions
//     loop at 1 kHz:
//         Tick t = end.tick(sensors, time_s); // no allocation, no system call, no lock
//         drive.set_torque(t.motor_torque_nm); display.show(t.indicator);
//
// tick() and the link thread share only lock-free rings (commands in, samples out) and atomics;
// a session's configuration is built by the link thread and handed over by an atomic pointer.
#pragma once

#include <atomic>
#include <cstdint>
#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include "dammrl/limits.hpp"
#include "dammrl/protocol.hpp"
#include "dammrl/servo.hpp"
#include "dammrl/spsc.hpp"

namespace dammrl {

// What the hardware measures, once per servo sample (the M1: joint angle, velocity, the force sensor split into
// toe and heel load, the therapist's enable switch).
struct Sensors {
    double angle_rad = 0;          // encoder angle, positive in plantarflexion
    double velocity_rad_s = 0;     // joint velocity (the speed limit's input)
    double front_pressure_n = 0;   // toe load cell
    double back_pressure_n = 0;    // heel load cell
    bool deadman_pressed = true;   // enable (dead-man) switch held
    bool at_mechanical_stop = false;
    bool sensor_fault = false;     // the hardware's own self-test failed
};

// What the hardware applies until the next servo sample.
struct Tick {
    double motor_torque_nm = 0;    // 0 whenever the drive is off
    bool drive_enabled = false;
    int indicator = 0;             // to show the patient (0 while the drive is off)
    uint16_t status = 0;           // proto::Status bits
    bool session_active = false;   // a configured session is streaming
    bool sample_published = false; // this tick handed a sample to the link (a copy of it follows)
    proto::SensorPayload sample;
};

// A sample handed from the tick to the link thread (sensor period k).
struct SampleRecord {
    int64_t gen = 0;
    int64_t k = 0;
    proto::SensorPayload payload;
};

// A validated command handed from the link thread to the tick, with its arrival in stream time.
struct CommandRecord {
    int64_t gen = 0;
    double arrival_s = 0;
    uint32_t seq = 0;
    ServoCommand cmd;
};

// A command the tick applied, at servo sample `servo_index` of the stream (for traces and replays).
struct AppliedRecord {
    int64_t servo_index = 0;
    uint32_t seq = 0;
    ServoCommand cmd;
};

// Why the robot stopped, written by the tick without formatting (the link thread formats it).
enum class StopCode : int { None = 0, RangeOfMotion, SpeedLimit, ServoFault, Deadman, SensorFault };
struct RtStop {
    StopCode code = StopCode::None;
    double t_s = 0, a = 0, b = 0, c = 0;
};

// Faults the simulated robot injects on the link (tests of the controller); see workbench robot-sim --fault.
enum class LinkFault : int { Malformed, Garbage, Oversized, Nan, OutOfOrder, Freeze, Disconnect, Stall };
struct LinkFaultRequest {
    LinkFault kind = LinkFault::Garbage;
    double number = 0;     // count or seconds
    int field = 1;         // Nan: index of the SENSOR field (0 time_s .. 6 human_pd_torque_nm)
    int64_t before_k = 0;  // the fault goes on the link after every sample k < before_k and before the others
};

struct SessionReport {
    std::string outcome = "running";   // finished, protective_stop, link_lost, rejected
    std::string stop_cause;
    int64_t samples_sent = 0, commands_applied = 0;
    bool configured = false;
    std::vector<std::string> rejected;   // reasons of the frames and commands refused
};

struct RobotEndOptions {
    std::string robot_name = "workbench robot-sim (C++)";
    std::string subject = "default";
    Mechanics mechanics;
    RobotLimits limits;
    std::optional<std::string> key;          // shared session key (authenticated link)
    std::string host = "127.0.0.1";
    double sensor_period_s = 0.01, servo_dt_s = 1e-3, speed = 1.0;
    double stop_linger_s = 0.5;
    bool trace = false;                      // keep the applied commands (AppliedRecord) for replay
    std::function<void(const std::string&)> log;
    // Stream time of a command arriving now (default: the newest tick's time: it applies at the next tick).
    std::function<double()> arrival_time_s;
};

class RobotEnd {
public:
    explicit RobotEnd(RobotEndOptions opt);
    ~RobotEnd();
    RobotEnd(const RobotEnd&) = delete;
    RobotEnd& operator=(const RobotEnd&) = delete;

    // Listen (port 0: a free one); returns the bound port. Throws std::runtime_error naming the problem.
    int bind(int port);
    // Run the link thread: serve `sessions` sessions (<= 0: until stop()).
    void start(int sessions);
    void stop();
    // Block until the link thread has served its sessions; the exit code (0 finished, 3 protective stop, 1 none).
    int join();

    // ---- the real-time side (one thread: the servo loop) -----------------------------------
    // One servo sample at robot time t_s (any clock; streams start at the tick that adopts a session).
    Tick tick(const Sensors& s, double t_s);

    // ---- a session without a link (benchmarks, commissioning; only while no link thread runs) ----
    void local_session(const ServoConfig& cfg);
    bool local_command(const ServoCommand& cmd, uint32_t seq, double arrival_s);
    bool local_sample(SampleRecord& out);

    // ---- supervision (any thread) ------------------------------------------------------------
    void operator_reset();                          // the reset button: clears a latched stop (SIGUSR1)
    bool latched() const { return latched_.load(); }
    bool stopped() const { return stop_owner_.load(std::memory_order_acquire) != 0; }
    int64_t session_generation() const { return gen_.load(std::memory_order_acquire); }
    bool session_active() const { return active_.load(std::memory_order_acquire); }
    int64_t acked_sample() const { return acked_k_.load(std::memory_order_acquire); }   // -1: none yet
    double last_command_wall_s() const { return last_cmd_wall_.load(std::memory_order_acquire); }
    double link_timeout_s() const { return link_timeout_.load(); }
    void inject(const LinkFaultRequest& f);         // simulated robot only
    bool pop_applied(AppliedRecord& out);           // trace consumer (one thread)
    // The configuration of the newest session (valid for the life of the object); nullptr before the first.
    const ServoConfig* config() const { Prepared* p = pending_.load(std::memory_order_acquire); return p ? &p->cfg : nullptr; }
    std::vector<SessionReport> reports() const { return reports_; }   // after join()
    static double now_s();

private:
    struct Session;
    struct Prepared {                       // built by the link thread; the tick only reads it
        ServoConfig cfg;
        Servo servo;
    };

    void serve(int sessions);
    void serve_one(int fd, int index);
    void take_reset();
    void report_event(const SessionReport& r, int index) const;
    void log(const std::string& msg) const;

    RobotEndOptions opt_;
    int listen_fd_ = -1;
    std::thread thread_;
    std::atomic<bool> stopping_{false};
    std::atomic<bool> latched_{false};
    std::atomic<bool> reset_request_{false};
    std::string latched_cause_;             // link thread only

    // hand-over
    SpscRing<CommandRecord> commands_{512};
    SpscRing<SampleRecord> samples_{2048};
    SpscRing<AppliedRecord> applied_{8192};
    SpscRing<LinkFaultRequest> faults_{64};
    std::atomic<int64_t> gen_{0};
    std::atomic<bool> active_{false};
    std::atomic<int> stop_owner_{0};        // 0 none, 1 link, 2 tick
    RtStop rt_stop_;                        // written by the tick before it wins stop_owner_
    std::atomic<int64_t> acked_k_{-1};
    std::atomic<double> last_cmd_wall_{0.0};
    std::atomic<double> link_timeout_{0.25};
    std::atomic<double> last_tick_s_{0.0};
    std::atomic<int64_t> applied_count_{0};

    // tick-only state
    struct RtState {
        int64_t gen = 0;
        Prepared* p = nullptr;
        bool active = false;
        double t0 = 0;
        int64_t n = 0;                        // servo samples since the stream started
        ServoCommand cmd;
        uint32_t cmd_seq = proto::kNoCommand;
        double sums[3] = {0, 0, 0};
        bool sat = false, at_stop = false;
        double omega_prev = 0;
        bool stop_seen = false;
    } rt_;
    std::atomic<Prepared*> pending_{nullptr};
    std::vector<std::unique_ptr<Prepared>> prepared_;   // kept for the life of the object
    std::vector<SessionReport> reports_;
};

}  // namespace dammrl
