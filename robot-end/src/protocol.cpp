#include "dammrl/protocol.hpp"

#include <openssl/crypto.h>
#include <openssl/evp.h>
#include <openssl/hmac.h>
#include <zlib.h>

#include <cmath>
#include <cstdio>
#include <cstring>
#include <stdexcept>

namespace dammrl::proto {

const char* type_name(int type) {
    switch (type) {
        case HELLO: return "HELLO";
        case WELCOME: return "WELCOME";
        case CONFIGURE: return "CONFIGURE";
        case READY: return "READY";
        case REJECT: return "REJECT";
        case SENSOR: return "SENSOR";
        case COMMAND: return "COMMAND";
        case HEARTBEAT: return "HEARTBEAT";
        case STOP: return "STOP";
        case BYE: return "BYE";
        default: return nullptr;
    }
}

bool is_json_type(int type) {
    return type == HELLO || type == WELCOME || type == CONFIGURE || type == READY || type == REJECT || type == STOP ||
           type == BYE;
}

namespace {

void put_u16(uint8_t*& p, uint16_t v) { *p++ = uint8_t(v >> 8); *p++ = uint8_t(v); }
void put_u32(uint8_t*& p, uint32_t v) { for (int s = 24; s >= 0; s -= 8) *p++ = uint8_t(v >> s); }
void put_f64(uint8_t*& p, double x) {
    uint64_t v;
    std::memcpy(&v, &x, 8);
    for (int s = 56; s >= 0; s -= 8) *p++ = uint8_t(v >> s);
}
uint16_t get_u16(const uint8_t*& p) { uint16_t v = uint16_t((p[0] << 8) | p[1]); p += 2; return v; }
uint32_t get_u32(const uint8_t*& p) {
    uint32_t v = (uint32_t(p[0]) << 24) | (uint32_t(p[1]) << 16) | (uint32_t(p[2]) << 8) | p[3];
    p += 4;
    return v;
}
double get_f64(const uint8_t*& p) {
    uint64_t v = 0;
    for (int i = 0; i < 8; ++i) v = (v << 8) | p[i];
    p += 8;
    double x;
    std::memcpy(&x, &v, 8);
    return x;
}

std::string repr(double x) { return json::py_repr(x); }

std::string hex2(int v) {
    char buf[8];
    std::snprintf(buf, sizeof buf, "0x%02x", v & 0xFF);
    return buf;
}

}  // namespace

void pack_sensor(const SensorPayload& s, uint8_t* p) {
    for (double x : {s.time_s, s.angle_rad, s.front_pressure_n, s.back_pressure_n, s.motor_torque_nm,
                     s.machine_torque_nm, s.human_pd_torque_nm})
        put_f64(p, x);
    put_u16(p, s.status);
    *p++ = uint8_t(s.indicator);
    put_u32(p, s.command_seq);
}

void pack_command(const CommandPayload& c, uint8_t* p) {
    put_u32(p, c.sensor_seq_ack);
    *p++ = c.enable;
    *p++ = c.mode;
    *p++ = uint8_t(c.indicator);
    *p++ = c.machine_index;
    *p++ = uint8_t(c.human_index);
    for (double x : {c.machine_kp, c.machine_ki, c.machine_kd, c.human_kp, c.human_kd, c.ref_time_s, c.ref_angle_rad,
                     c.ref_velocity_rad_s, c.ref_acceleration_rad_s2, c.torque_nm})
        put_f64(p, x);
}

void pack_heartbeat(const HeartbeatPayload& h, uint8_t* p) {
    put_f64(p, h.time_s);
    *p = h.reply ? 1 : 0;
}

uint32_t crc32(const uint8_t* data, size_t n) {
    return static_cast<uint32_t>(::crc32(0L, data, static_cast<uInt>(n)));
}

std::array<uint8_t, 32> hmac_sha256(const std::string& key, const uint8_t* data, size_t n) {
    std::array<uint8_t, 32> out{};
    unsigned int len = 0;
    HMAC(EVP_sha256(), key.data(), static_cast<int>(key.size()), data, n, out.data(), &len);
    return out;
}

std::string to_hex(const std::string& bytes) {
    static const char* d = "0123456789abcdef";
    std::string out;
    for (unsigned char c : bytes) { out += d[c >> 4]; out += d[c & 15]; }
    return out;
}

std::optional<std::string> from_hex(const std::string& hex) {
    if (hex.size() % 2) return std::nullopt;
    std::string out;
    auto nib = [](char c) -> int {
        if (c >= '0' && c <= '9') return c - '0';
        if (c >= 'a' && c <= 'f') return c - 'a' + 10;
        if (c >= 'A' && c <= 'F') return c - 'A' + 10;
        return -1;
    };
    for (size_t i = 0; i < hex.size(); i += 2) {
        int a = nib(hex[i]), b = nib(hex[i + 1]);
        if (a < 0 || b < 0) return std::nullopt;
        out += static_cast<char>((a << 4) | b);
    }
    return out;
}

// ---- authentication -----------------------------------------------------------------------
LinkAuth::LinkAuth(std::string key, bool robot) : key_(std::move(key)), robot_(robot) {
    if (key_.size() < kMinKeyBytes) throw std::invalid_argument("a session key needs at least 16 bytes");
    tx_ = robot ? "r2c" : "c2r";
    rx_ = robot ? "c2r" : "r2c";
}

std::string LinkAuth::derive(const std::string& dir, const std::string& phase, const std::string& cn,
                             const std::string& sn) const {
    std::string label = "dammrl.robot/1|" + dir + "|" + phase + "|" + cn + "|" + sn;
    auto it = cache_.find(label);
    if (it != cache_.end()) return it->second;
    auto mac = hmac_sha256(key_, reinterpret_cast<const uint8_t*>(label.data()), label.size());
    return cache_[label] = std::string(reinterpret_cast<const char*>(mac.data()), mac.size());
}

std::string LinkAuth::key_for(const std::string& dir, int type) const {
    if (type == HELLO) return derive(dir, "hello", "", "");
    if (type == WELCOME) return client_nonce.empty() ? std::string() : derive(dir, "welcome", client_nonce, "");
    if (!client_nonce.empty() && !server_nonce.empty()) return derive(dir, "session", client_nonce, server_nonce);
    if (type == REJECT)
        return client_nonce.empty() ? derive(dir, "hello", "", "") : derive(dir, "welcome", client_nonce, "");
    return std::string();
}

std::array<uint8_t, kTagBytes> LinkAuth::tag(int type, const uint8_t* data, size_t n) const {
    std::string key = key_for(tx_, type);
    if (key.empty()) throw std::runtime_error(std::string("cannot send ") + type_name(type) + " before the session keys exist");
    auto mac = hmac_sha256(key, data, n);
    std::array<uint8_t, kTagBytes> out{};
    std::memcpy(out.data(), mac.data(), kTagBytes);
    return out;
}

std::optional<std::string> LinkAuth::verify(int type, const uint8_t* data, size_t n, const uint8_t* tag) const {
    std::string key = key_for(rx_, type);
    if (key.empty()) return std::string("no session key yet (a session frame before the handshake)");
    auto mac = hmac_sha256(key, data, n);
    if (CRYPTO_memcmp(mac.data(), tag, kTagBytes) != 0)
        return std::string("authentication failed (wrong key, forged or from another session)");
    return std::nullopt;
}

namespace {
std::optional<std::string> nonce_of(const json::Value* v) {
    if (!v || v->kind != json::Kind::String || v->text.size() != 32) return std::nullopt;
    return from_hex(v->text);
}
}  // namespace

std::optional<std::string> LinkAuth::observe(int type, const json::Value& body) {
    if (type == HELLO && robot_) {
        if (!client_nonce.empty()) return std::string("a second HELLO in one session");
        auto n = nonce_of(body.find("nonce"));
        if (!n) return std::string("HELLO field 'nonce' must be 32 hex digits on an authenticated link");
        client_nonce = *n;
    } else if (type == WELCOME && !robot_) {
        if (!server_nonce.empty()) return std::string("a second WELCOME in one session");
        auto c = nonce_of(body.find("client_nonce"));
        if (!c || *c != client_nonce)
            return std::string("WELCOME field 'client_nonce' does not answer this session's HELLO (replayed?)");
        auto n = nonce_of(body.find("nonce"));
        if (!n) return std::string("WELCOME field 'nonce' must be 32 hex digits on an authenticated link");
        server_nonce = *n;
    }
    return std::nullopt;
}

std::pair<std::string, std::string> LinkAuth::welcome_fields(const std::string& server_nonce_bytes) {
    if (client_nonce.empty()) throw std::invalid_argument("WELCOME before an authenticated HELLO");
    server_nonce = server_nonce_bytes;
    return {to_hex(client_nonce), to_hex(server_nonce)};
}

// ---- encoding -----------------------------------------------------------------------------
std::vector<uint8_t> encode(int type, uint32_t seq, const uint8_t* payload, size_t n, const LinkAuth* auth) {
    if (n > kMaxPayload) throw std::invalid_argument("payload exceeds the 1024-byte limit");
    std::vector<uint8_t> out(kHeaderBytes + n + kTrailerBytes + (auth ? kTagBytes : 0));
    uint8_t* p = out.data();
    *p++ = 'D';
    *p++ = 'M';
    *p++ = kVersion;
    *p++ = uint8_t(auth ? (type | kAuthFlag) : type);
    put_u16(p, uint16_t(n));
    put_u32(p, seq);
    if (n) std::memcpy(p, payload, n);
    p += n;
    uint32_t crc = crc32(out.data(), kHeaderBytes + n);
    put_u32(p, crc);
    if (auth) {
        auto t = auth->tag(type, out.data(), kHeaderBytes + n);
        std::memcpy(p, t.data(), kTagBytes);
    }
    return out;
}

std::vector<uint8_t> encode_json(int type, uint32_t seq, const json::Value& body, const LinkAuth* auth) {
    std::string text = json::dump(body);
    return encode(type, seq, reinterpret_cast<const uint8_t*>(text.data()), text.size(), auth);
}

// ---- decoding -----------------------------------------------------------------------------
namespace {
void check_gain(double v, const char* name) {
    if (!std::isfinite(v) || v < 0)
        throw std::invalid_argument(std::string("field '") + name + "' must be a finite number >= 0, got " + repr(v));
}
}  // namespace

Item decode_payload(int type, uint32_t seq, const uint8_t* payload, size_t n) {
    Item it;
    it.type = type;
    it.seq = seq;
    const char* name = type_name(type);
    if (!name) throw std::invalid_argument("unknown frame type " + hex2(type));
    if (is_json_type(type)) {
        std::string text(reinterpret_cast<const char*>(payload), n);
        if (!json::valid_utf8(text)) throw std::invalid_argument(std::string(name) + " payload is not UTF-8");
        try {
            it.body = json::parse(text);
        } catch (const json::ParseError& e) {
            throw std::invalid_argument(std::string(name) + " payload is not valid JSON: " + e.what());
        }
        if (it.body.kind != json::Kind::Dict)
            throw std::invalid_argument(std::string(name) + " payload must be a JSON object, got " +
                                        json::type_name(it.body));
        return it;
    }
    size_t want = type == SENSOR ? kSensorPayload : type == COMMAND ? kCommandPayload : kHeartbeatPayload;
    if (n != want)
        throw std::invalid_argument(std::string(name) + " payload is " + std::to_string(n) + " bytes, expected " +
                                    std::to_string(want));
    const uint8_t* p = payload;
    if (type == SENSOR) {
        SensorPayload& s = it.sensor;
        for (double* f : {&s.time_s, &s.angle_rad, &s.front_pressure_n, &s.back_pressure_n, &s.motor_torque_nm,
                          &s.machine_torque_nm, &s.human_pd_torque_nm})
            *f = get_f64(p);
        s.status = get_u16(p);
        s.indicator = int8_t(*p++);
        s.command_seq = get_u32(p);
        if (s.indicator < -2 || s.indicator > 2)
            throw std::invalid_argument("SENSOR field 'indicator' must be in -2..2, got " + std::to_string(s.indicator));
        return it;
    }
    if (type == HEARTBEAT) {
        double t = get_f64(p);
        uint8_t flags = *p;
        if (flags & ~1) throw std::invalid_argument("HEARTBEAT field 'flags' has unknown bits " + hex2(flags));
        if (!std::isfinite(t)) throw std::invalid_argument("HEARTBEAT field 'time_s' is not finite (" + repr(t) + ")");
        it.heartbeat = {t, (flags & 1) != 0};
        return it;
    }
    CommandPayload& c = it.command;
    c.sensor_seq_ack = get_u32(p);
    c.enable = *p++;
    c.mode = *p++;
    c.indicator = int8_t(*p++);
    c.machine_index = *p++;
    c.human_index = int8_t(*p++);
    for (double* f : {&c.machine_kp, &c.machine_ki, &c.machine_kd, &c.human_kp, &c.human_kd, &c.ref_time_s,
                      &c.ref_angle_rad, &c.ref_velocity_rad_s, &c.ref_acceleration_rad_s2, &c.torque_nm})
        *f = get_f64(p);
    if (c.enable > 1) throw std::invalid_argument("COMMAND field 'enable' must be 0 or 1, got " + std::to_string(c.enable));
    if (c.mode > 1)
        throw std::invalid_argument("COMMAND field 'mode' must be 0 (selection) or 1 (torque), got " +
                                    std::to_string(c.mode));
    if (c.indicator < -2 || c.indicator > 2)
        throw std::invalid_argument("COMMAND field 'indicator' must be in -2..2, got " + std::to_string(c.indicator));
    if (c.human_index < -1)
        throw std::invalid_argument("COMMAND field 'human_index' must be >= -1, got " + std::to_string(c.human_index));
    check_gain(c.machine_kp, "machine_kp");
    check_gain(c.machine_ki, "machine_ki");
    check_gain(c.machine_kd, "machine_kd");
    check_gain(c.human_kp, "human_kp");
    check_gain(c.human_kd, "human_kd");
    const std::pair<const char*, double> finite[] = {{"ref_time_s", c.ref_time_s}, {"ref_angle_rad", c.ref_angle_rad},
        {"ref_velocity_rad_s", c.ref_velocity_rad_s}, {"ref_acceleration_rad_s2", c.ref_acceleration_rad_s2},
        {"torque_nm", c.torque_nm}};
    for (const auto& f : finite)
        if (!std::isfinite(f.second))
            throw std::invalid_argument(std::string("COMMAND field '") + f.first + "' is not finite (" + repr(f.second) + ")");
    return it;
}

namespace {
Item rejected(const std::string& kind, const std::string& reason, bool fatal, uint32_t seq) {
    Item it;
    it.kind = Item::Rejected;
    it.rejected_kind = kind;
    it.reason = reason;
    it.fatal = fatal;
    it.seq = seq;
    return it;
}
}  // namespace

std::vector<Item> Decoder::feed(const uint8_t* data, size_t n) {
    std::vector<Item> out;
    if (fatal_) return out;
    buf_.insert(buf_.end(), data, data + n);
    size_t pos = 0;
    while (buf_.size() - pos >= kHeaderBytes) {
        const uint8_t* h = buf_.data() + pos;
        int version = h[2], ftype = h[3];
        const uint8_t* q = h + 4;
        size_t length = get_u16(q);
        uint32_t seq = get_u32(q);
        std::string fault_kind, why;
        if (h[0] != 'D' || h[1] != 'M') {
            char buf[64];
            std::snprintf(buf, sizeof buf, "bad magic b'\\x%02x\\x%02x' (expected b'DM'): stream out of step", h[0], h[1]);
            fault_kind = "desync";
            why = buf;
        } else if (version != kVersion) {
            fault_kind = "version";
            why = "frame seq " + std::to_string(seq) + ": protocol version " + std::to_string(version) +
                  " not supported (this side speaks 1)";
        } else if (length > kMaxPayload) {
            fault_kind = "oversized";
            why = "frame seq " + std::to_string(seq) + " type " + hex2(ftype) + ": payload of " + std::to_string(length) +
                  " bytes exceeds the 1024-byte limit";
        }
        if (!fault_kind.empty()) {
            fatal_ = true;
            out.push_back(rejected(fault_kind, why, true, seq));
            buf_.clear();
            return out;
        }
        size_t tag_len = (ftype & kAuthFlag) ? kTagBytes : 0;
        size_t body_n = kHeaderBytes + length;
        size_t end = body_n + kTrailerBytes + tag_len;
        if (buf_.size() - pos < end) break;
        const uint8_t* t = h + body_n;
        uint32_t crc = get_u32(t);
        Item it = frame(ftype, seq, h, body_n, crc, tag_len ? h + body_n + kTrailerBytes : nullptr);
        pos += end;
        if (it.kind == Item::Gap) {
            Item gap;
            gap.kind = Item::Gap;
            gap.gap_expected = it.gap_expected;
            gap.seq = seq;
            out.push_back(gap);
            it.kind = Item::Frame;
        }
        out.push_back(std::move(it));
    }
    buf_.erase(buf_.begin(), buf_.begin() + static_cast<long>(pos));
    return out;
}

Item Decoder::frame(int ftype, uint32_t seq, const uint8_t* body, size_t body_n, uint32_t crc, const uint8_t* tag) {
    int base = ftype & ~kAuthFlag;
    if (crc32(body, body_n) != crc) return rejected("malformed", "frame seq " + std::to_string(seq) + " type " + hex2(base) + ": CRC mismatch", false, seq);
    if (base != REJECT) {
        std::string why;
        if (!auth_) {
            if (tag) why = "frame seq " + std::to_string(seq) + " type " + hex2(base) +
                           " carries an authentication tag, but this side has no session key";
        } else if (!tag) {
            why = "frame seq " + std::to_string(seq) + " type " + hex2(base) +
                  ": unauthenticated frame refused (this link needs the key)";
        } else if (auto v = auth_->verify(base, body, body_n, tag)) {
            why = "frame seq " + std::to_string(seq) + " type " + hex2(base) + ": " + *v;
        }
        if (!why.empty()) return rejected("unauthenticated", why, false, seq);
    }
    Item it;
    try {
        it = decode_payload(base, seq, body + kHeaderBytes, body_n - kHeaderBytes);
    } catch (const std::invalid_argument& e) {
        return rejected("malformed", "frame seq " + std::to_string(seq) + ": " + e.what(), false, seq);
    }
    bool gap = false;
    if (last_seq_) {
        if (seq <= *last_seq_)
            return rejected("out_of_order", std::string(type_name(base)) + " frame seq " + std::to_string(seq) +
                                                " after seq " + std::to_string(*last_seq_) + ": out of order", false, seq);
        gap = seq != *last_seq_ + 1;
    }
    if (auth_ && is_json_type(base)) {
        if (auto why = auth_->observe(base, it.body))
            return rejected("unauthenticated", "frame seq " + std::to_string(seq) + ": " + *why, false, seq);
    }
    if (gap) {
        it.kind = Item::Gap;
        it.gap_expected = *last_seq_ + 1;
    }
    last_seq_ = seq;
    return it;
}

}  // namespace dammrl::proto
