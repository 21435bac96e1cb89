#include "pedal.hpp"

#include <cmath>
#include <fstream>
#include <sstream>

namespace dammrl::sim {

namespace {
constexpr double kPi = 3.14159265358979323846;

double field(const json::Value& obj, const std::string& key, double deflt, const std::string& where) {
    const json::Value* v = obj.find(key);
    if (!v) return deflt;
    if (v->kind != json::Kind::Number || !std::isfinite(v->number))
        throw ConfigError(where + key, "must be a finite number");
    return v->number;
}

void expm3(const double m[3][3], double out[3][3]) {
    // Taylor series with scaling and squaring (the augmented ZOH matrix is small at 1 ms)
    double norm = 0;
    for (int i = 0; i < 3; ++i) {
        double row = 0;
        for (int j = 0; j < 3; ++j) row += std::fabs(m[i][j]);
        norm = std::max(norm, row);
    }
    int squarings = 0;
    while (norm > 0.5) { norm /= 2; ++squarings; }
    double scale = std::ldexp(1.0, -squarings);
    double a[3][3], term[3][3], sum[3][3];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) {
            a[i][j] = m[i][j] * scale;
            term[i][j] = sum[i][j] = i == j ? 1.0 : 0.0;
        }
    for (int k = 1; k <= 30; ++k) {
        double next[3][3] = {};
        for (int i = 0; i < 3; ++i)
            for (int j = 0; j < 3; ++j) {
                for (int l = 0; l < 3; ++l) next[i][j] += term[i][l] * a[l][j];
                next[i][j] /= k;
            }
        for (int i = 0; i < 3; ++i)
            for (int j = 0; j < 3; ++j) { term[i][j] = next[i][j]; sum[i][j] += next[i][j]; }
    }
    for (int s = 0; s < squarings; ++s) {
        double sq[3][3] = {};
        for (int i = 0; i < 3; ++i)
            for (int j = 0; j < 3; ++j)
                for (int l = 0; l < 3; ++l) sq[i][j] += sum[i][l] * sum[l][j];
        for (int i = 0; i < 3; ++i)
            for (int j = 0; j < 3; ++j) sum[i][j] = sq[i][j];
    }
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) out[i][j] = sum[i][j];
}
}  // namespace

void zoh(const double a[2][2], const double b[2], double dt, double ad[2][2], double bd[2]) {
    double m[3][3] = {{a[0][0] * dt, a[0][1] * dt, b[0] * dt}, {a[1][0] * dt, a[1][1] * dt, b[1] * dt}, {0, 0, 0}};
    double e[3][3];
    expm3(m, e);
    for (int i = 0; i < 2; ++i) {
        for (int j = 0; j < 2; ++j) ad[i][j] = e[i][j];
        bd[i] = e[i][2];
    }
}

Subject Subject::load(const std::string& path) {
    std::ifstream in(path, std::ios::binary);
    if (!in) throw ConfigError("model", "cannot read the subject model file " + path);
    std::stringstream ss;
    ss << in.rdbuf();
    json::Value d;
    try {
        d = json::parse(ss.str());
    } catch (const json::ParseError& e) {
        throw ConfigError("model", path + " is not valid JSON: " + e.what());
    }
    const json::Value* schema = d.find("schema");
    if (!schema || schema->kind != json::Kind::String || schema->text != "dammrl.submodels/1")
        throw ConfigError("schema", path + ": 'schema' must be 'dammrl.submodels/1'");
    Subject s;
    const json::Value* name = d.find("subject");
    if (!name || name->kind != json::Kind::String || name->text.empty())
        throw ConfigError("subject", path + ": 'subject' must be a non-empty string");
    s.name = name->text;
    const json::Value* bio = d.find("biofeedback");
    if (!bio || bio->kind != json::Kind::Dict) throw ConfigError("biofeedback", path + ": missing 'biofeedback'");
    const json::Value* st = bio->find("structure");
    const json::Value* params = bio->find("params");
    if (!st || st->kind != json::Kind::String || (st->text != "fopdt" && st->text != "sopdt"))
        throw ConfigError("biofeedback.structure", path + ": unknown biofeedback structure");
    if (!params || params->kind != json::Kind::Dict) throw ConfigError("biofeedback.params", path + ": missing 'params' object");
    s.structure = st->text;
    s.gain = field(*params, "gain_n", NAN, "biofeedback.params.");
    s.delay = field(*params, "delay_s", NAN, "biofeedback.params.");
    if (s.structure == "fopdt") {
        s.time_constant = field(*params, "time_constant_s", NAN, "biofeedback.params.");
    } else {
        s.wn = field(*params, "natural_frequency_rad_s", NAN, "biofeedback.params.");
        s.zeta = field(*params, "damping_ratio", NAN, "biofeedback.params.");
    }
    if (std::isnan(s.gain) || std::isnan(s.delay) || std::isnan(s.time_constant) || std::isnan(s.wn) || std::isnan(s.zeta))
        throw ConfigError("biofeedback.params", path + ": missing " + s.structure + " parameter(s)");
    if (const json::Value* plant = d.find("plant"); plant && plant->kind == json::Kind::Dict) {
        const json::Value* p = plant->find("params");
        if (!p || p->kind != json::Kind::Dict) throw ConfigError("plant.params", path + ": 'plant.params' must be an object");
        const std::string w = "plant.params.";
        s.inertia = field(*p, "inertia_kg_m2", s.inertia, w);
        s.damping = field(*p, "damping_nm_s_per_rad", s.damping, w);
        s.stiffness = field(*p, "stiffness_nm_per_rad", s.stiffness, w);
        s.coulomb = field(*p, "coulomb_friction_nm", s.coulomb, w);
        s.gravity = field(*p, "gravity_torque_nm", s.gravity, w);
        s.smoothing = field(*p, "coulomb_smoothing_rad_s", s.smoothing, w);
        s.rom_plantar = field(*p, "rom_plantar_rad", s.rom_plantar, w);
        s.rom_dorsi = field(*p, "rom_dorsi_rad", s.rom_dorsi, w);
        s.torque_limit = field(*p, "torque_limit_nm", s.torque_limit, w);
    }
    if (const json::Value* cal = d.find("calibration"); cal && cal->kind == json::Kind::Dict) {
        s.dp_max = field(*cal, "max_pressure_difference_n", s.dp_max, "calibration.");
        s.lever = field(*cal, "lever_arm_m", s.lever, "calibration.");
    }
    if (const json::Value* nz = d.find("noise"); nz && nz->kind == json::Kind::Dict) {
        const std::string w = "noise.";
        s.counts = field(*nz, "encoder_counts_per_rev", s.counts, w);
        s.enc_sd = field(*nz, "encoder_noise_rad", s.enc_sd, w);
        s.p_sd = field(*nz, "pressure_noise_n", s.p_sd, w);
        s.drift_sd = field(*nz, "pressure_drift_n_per_s", s.drift_sd, w);
        s.human_sd = field(*nz, "human_noise_n", s.human_sd, w);
        s.human_tc = field(*nz, "human_noise_time_constant_s", s.human_tc, w);
    }
    if (!(s.inertia > 0 && s.smoothing > 0 && s.rom_plantar > 0 && s.rom_dorsi > 0 && s.torque_limit > 0))
        throw ConfigError("plant.params", path + ": inertia, smoothing, stops and the motor limit must be > 0");
    if (!(s.dp_max > 0 && s.lever > 0)) throw ConfigError("calibration", path + ": dp_max and the lever arm must be > 0");
    if (!(s.counts >= 1 && s.human_tc > 0)) throw ConfigError("noise", path + ": encoder counts >= 1 and a noise time constant > 0 needed");
    return s;
}

Mechanics Subject::mechanics() const {
    Mechanics m;
    m.angle_min_rad = -rom_dorsi;
    m.angle_max_rad = rom_plantar;
    m.torque_limit_nm = torque_limit;
    return m;
}

Pedal::Pedal(const Subject& s, double dt, double base, uint64_t seed) : s_(s), dt_(dt), base_(base), rng_(seed) {
    double a[2][2] = {{0, 1}, {-s.stiffness / s.inertia, -s.damping / s.inertia}};
    double b[2] = {0, 1 / s.inertia};
    double ad[2][2], bd[2];
    zoh(a, b, dt, ad, bd);
    double p[6] = {ad[0][0], ad[0][1], ad[1][0], ad[1][1], bd[0], bd[1]};
    std::copy(p, p + 6, pa_);
    if (s.structure == "fopdt") {
        double ha[2][2] = {{-1 / s.time_constant, 0}, {0, 0}};
        double hb[2] = {s.gain / s.time_constant, 0};
        zoh(ha, hb, dt, ad, bd);
    } else {
        double ha[2][2] = {{0, 1}, {-(s.wn * s.wn), -2 * s.zeta * s.wn}};
        double hb[2] = {0, s.gain * (s.wn * s.wn)};
        zoh(ha, hb, dt, ad, bd);
    }
    double h[6] = {ad[0][0], ad[0][1], ad[1][0], ad[1][1], bd[0], bd[1]};
    std::copy(h, h + 6, ha_);
    long delay = std::lrint(std::nearbyint(s.delay / dt));
    vhist_.assign(static_cast<size_t>(delay + 1), 0);
    q_ = 2 * kPi / s.counts;
    hn_a_ = std::exp(-dt / s.human_tc);
    hn_b_ = s.human_sd * std::sqrt(1.0 - hn_a_ * hn_a_);
    human_noise_ = s.human_sd * gauss();
    drift_f_ = s.drift_sd * gauss();
    drift_b_ = s.drift_sd * gauss();
    dp_true = human_noise_;
    measure();
}

void Pedal::measure() {
    theta_meas = std::nearbyint((theta + s_.enc_sd * gauss()) / q_) * q_;
    double t = static_cast<double>(step_count_) * dt_;
    double dp = dp_true;
    front = base_ + (dp > 0 ? dp : 0.0) + s_.p_sd * gauss() + drift_f_ * t;
    back = base_ + (dp < 0 ? -dp : 0.0) + s_.p_sd * gauss() + drift_b_ * t;
}

Sensors Pedal::sensors() const {
    Sensors s;
    s.angle_rad = theta_meas;
    s.velocity_rad_s = omega;
    s.front_pressure_n = front;
    s.back_pressure_n = back;
    s.deadman_pressed = deadman;
    s.at_mechanical_stop = at_stop;
    return s;
}

void Pedal::step(double motor, int indicator) {
    size_t n = vhist_.size();
    vpos_ = (vpos_ + 1) % n;
    vhist_[vpos_] = indicator;
    double u_bf = n > 1 ? double(vhist_[(vpos_ + 1) % n]) : double(vhist_[vpos_]);
    double torque = motor + s_.lever * dp_true;
    if (!(s_.coulomb == 0.0 && s_.gravity == 0.0))
        torque -= s_.coulomb * std::tanh(omega / s_.smoothing) + s_.gravity * std::cos(theta);
    double th = pa_[0] * theta + pa_[1] * omega + pa_[4] * torque;
    double om = pa_[2] * theta + pa_[3] * omega + pa_[5] * torque;
    const double lo = -s_.rom_dorsi, hi = s_.rom_plantar;
    at_stop = false;
    if (th <= lo) {
        th = lo;
        om = om < 0 ? 0.0 : om;
        at_stop = true;
    } else if (th >= hi) {
        th = hi;
        om = om > 0 ? 0.0 : om;
        at_stop = true;
    }
    theta = th;
    omega = om;
    double x0 = ha_[0] * xb0_ + ha_[1] * xb1_ + ha_[4] * u_bf;
    double x1 = ha_[2] * xb0_ + ha_[3] * xb1_ + ha_[5] * u_bf;
    xb0_ = x0;
    xb1_ = x1;
    human_noise_ = hn_a_ * human_noise_ + hn_b_ * gauss();
    dp_true = xb0_ + human_noise_;
    ++step_count_;
    measure();
}

}  // namespace dammrl::sim
