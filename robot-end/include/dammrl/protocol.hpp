// The robot link protocol dammrl.robot, version 1: framing, payloads, authentication, decoding.
//
// The executable reference is workbench/robot/protocol.py; docs/protocol.md describes it. All
// integers are big-endian. Frame: "DM", version, type (0x80: tagged), payload length (u16),
// sequence number (u32), payload, CRC-32 (zlib) of everything before it, and on an
// authenticated link the first 16 bytes of HMAC-SHA256 of the same bytes under the session key.
#pragma once

#include <array>
#include <cstdint>
#include <map>
#include <optional>
#include <string>
#include <vector>

#include "dammrl/json.hpp"

namespace dammrl::proto {

constexpr const char* kProtocolName = "dammrl.robot";
constexpr int kVersion = 1;
constexpr size_t kHeaderBytes = 10;
constexpr size_t kTrailerBytes = 4;
constexpr size_t kMaxPayload = 1024;
constexpr uint8_t kAuthFlag = 0x80;
constexpr size_t kTagBytes = 16;
constexpr size_t kMinKeyBytes = 16;
constexpr size_t kSensorPayload = 63;
constexpr size_t kCommandPayload = 89;
constexpr size_t kHeartbeatPayload = 9;
constexpr uint32_t kNoCommand = 0xFFFFFFFFu;

enum FrameType : uint8_t {
    HELLO = 0x01, WELCOME = 0x02, CONFIGURE = 0x03, READY = 0x04, REJECT = 0x05,
    SENSOR = 0x10, COMMAND = 0x11, HEARTBEAT = 0x12, STOP = 0x13, BYE = 0x14,
};
const char* type_name(int type);      // "HELLO" ... or nullptr for an unknown type
bool is_json_type(int type);

enum Status : uint16_t {
    DRIVE_ENABLED = 0x01, PROTECTIVE_STOP = 0x02, DEADMAN_PRESSED = 0x04, AT_STOP = 0x08,
    TORQUE_SATURATED = 0x10, SENSOR_FAULT = 0x20,
};
constexpr uint8_t MODE_SELECTION = 0;
constexpr uint8_t MODE_TORQUE = 1;

struct SensorPayload {
    double time_s = 0, angle_rad = 0, front_pressure_n = 0, back_pressure_n = 0, motor_torque_nm = 0,
           machine_torque_nm = 0, human_pd_torque_nm = 0;
    uint16_t status = 0;
    int8_t indicator = 0;
    uint32_t command_seq = kNoCommand;
};

struct CommandPayload {
    uint32_t sensor_seq_ack = 0;
    uint8_t enable = 0, mode = 0;
    int8_t indicator = 0;
    uint8_t machine_index = 0;
    int8_t human_index = -1;
    double machine_kp = 0, machine_ki = 0, machine_kd = 0, human_kp = 0, human_kd = 0;
    double ref_time_s = 0, ref_angle_rad = 0, ref_velocity_rad_s = 0, ref_acceleration_rad_s2 = 0, torque_nm = 0;
};

struct HeartbeatPayload {
    double time_s = 0;
    bool reply = false;
};

// Big-endian packing of the binary payloads (writes exactly k*Payload bytes into out).
void pack_sensor(const SensorPayload& s, uint8_t* out);
void pack_command(const CommandPayload& c, uint8_t* out);
void pack_heartbeat(const HeartbeatPayload& h, uint8_t* out);

uint32_t crc32(const uint8_t* data, size_t n);
// HMAC-SHA256 (32 bytes) of data under key.
std::array<uint8_t, 32> hmac_sha256(const std::string& key, const uint8_t* data, size_t n);
std::string to_hex(const std::string& bytes);
std::optional<std::string> from_hex(const std::string& hex);   // nullopt unless even-length hex

// Per-frame authentication of the robot's end (role "robot") or the controller's ("controller").
// Keys: HMAC(shared, "dammrl.robot/1|" dir "|" phase "|" cn "|" sn), cn and sn the RAW 16-byte
// nonces (they travel as 32 hex digits in HELLO/WELCOME, but the derivation uses the bytes).
class LinkAuth {
public:
    LinkAuth(std::string key, bool robot);
    std::string derive(const std::string& dir, const std::string& phase, const std::string& cn,
                       const std::string& sn) const;
    // The key of a frame of this type in this direction now; empty before it exists.
    std::string key_for(const std::string& dir, int frame_type) const;
    std::array<uint8_t, kTagBytes> tag(int frame_type, const uint8_t* data, size_t n) const;   // throws if no key
    std::optional<std::string> verify(int frame_type, const uint8_t* data, size_t n, const uint8_t* tag) const;
    // A received HELLO (robot) / WELCOME (controller): take the nonces; a reason to refuse it.
    std::optional<std::string> observe(int frame_type, const json::Value& body);
    // Robot: make the server nonce; returns {client_nonce hex, nonce hex} for WELCOME.
    std::pair<std::string, std::string> welcome_fields(const std::string& server_nonce);
    const std::string& tx_dir() const { return tx_; }
    const std::string& rx_dir() const { return rx_; }
    std::string client_nonce, server_nonce;   // raw bytes; empty until known
private:
    std::string key_;
    bool robot_;
    std::string tx_, rx_;
    mutable std::map<std::string, std::string> cache_;
};

// Encode one frame from its payload bytes (header, payload, CRC, and the tag when auth is given).
std::vector<uint8_t> encode(int type, uint32_t seq, const uint8_t* payload, size_t n, const LinkAuth* auth);
std::vector<uint8_t> encode_json(int type, uint32_t seq, const json::Value& body, const LinkAuth* auth);

// One decoded item of the incoming stream.
struct Item {
    enum Kind { Frame, Rejected, Gap } kind = Frame;
    int type = 0;                       // frame type (without the flag)
    uint32_t seq = 0;
    json::Value body;                   // JSON frames
    SensorPayload sensor;
    CommandPayload command;
    HeartbeatPayload heartbeat;
    std::string rejected_kind;          // "malformed", "unauthenticated", "out_of_order", "desync", "version", "oversized"
    std::string reason;
    bool fatal = false;
    uint32_t gap_expected = 0;          // Gap: expected, seq = received
};

// Decode a payload whose framing and CRC are valid; throws std::invalid_argument naming the field.
Item decode_payload(int type, uint32_t seq, const uint8_t* payload, size_t n);

// Incremental decoder of one direction of the byte stream, with sequence checking (FrameDecoder).
class Decoder {
public:
    explicit Decoder(LinkAuth* auth) : auth_(auth) {}
    std::vector<Item> feed(const uint8_t* data, size_t n);
    bool fatal() const { return fatal_; }
    size_t buffered() const { return buf_.size(); }
private:
    Item frame(int ftype, uint32_t seq, const uint8_t* body, size_t body_n, uint32_t crc, const uint8_t* tag);
    LinkAuth* auth_;
    std::vector<uint8_t> buf_;
    std::optional<uint32_t> last_seq_;
    bool fatal_ = false;
};

}  // namespace dammrl::proto
