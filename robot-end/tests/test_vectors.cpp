// The codec against golden vectors (dammrl.robot-vectors/1, generated from the Python codec):
// every payload encodes to its frame, every frame decodes back to its payload, and the key
// derivation gives the derived keys. Usage: test_vectors VECTORS.json...
#include <cstdio>
#include <fstream>
#include <sstream>
#include <string>

#include "dammrl/protocol.hpp"

#include "check.hpp"

using namespace dammrl;

namespace {
using testing::check;
using testing::failures;
std::string text(const json::Value& v, const char* key) {
    const json::Value* f = v.find(key);
    return f && f->kind == json::Kind::String ? f->text : std::string();
}
std::string bytes(const std::string& hex) {
    auto b = proto::from_hex(hex);
    if (!b) throw std::runtime_error("bad hex in the vectors: " + hex.substr(0, 40));
    return *b;
}
std::string hex(const std::vector<uint8_t>& v) { return proto::to_hex(std::string(v.begin(), v.end())); }

// The re-encoded payload of a decoded item (binary: packed again; JSON: dumped with sorted keys).
std::string payload_of(const proto::Item& it) {
    if (proto::is_json_type(it.type)) return proto::to_hex(json::dump(it.body));
    std::vector<uint8_t> b(it.type == proto::SENSOR ? proto::kSensorPayload
                           : it.type == proto::COMMAND ? proto::kCommandPayload : proto::kHeartbeatPayload);
    if (it.type == proto::SENSOR) proto::pack_sensor(it.sensor, b.data());
    else if (it.type == proto::COMMAND) proto::pack_command(it.command, b.data());
    else proto::pack_heartbeat(it.heartbeat, b.data());
    return hex(b);
}
}  // namespace

int check_file(const char* path);

int main(int argc, char** argv) {
    if (argc < 2) {
        std::fprintf(stderr, "usage: test_vectors VECTORS.json...  (missing files are skipped; one must exist)\n");
        return 2;
    }
    int read = 0;
    for (int i = 1; i < argc; ++i) {
        std::ifstream probe(argv[i]);
        if (!probe) {
            std::printf("{\"vectors\": \"%s\", \"skipped\": \"absent\"}\n", argv[i]);
            continue;
        }
        ++read;
        check_file(argv[i]);
    }
    if (!read) std::fprintf(stderr, "FAIL: none of the vector files exists\n");
    return failures || !read ? 1 : 0;
}

int check_file(const char* path) {
    std::ifstream in(path);
    std::stringstream ss;
    ss << in.rdbuf();
    json::Value v = json::parse(ss.str());
    check(text(v, "schema") == "dammrl.robot-vectors/1", "schema");
    const std::string key = bytes(text(v, "key_hex"));
    const std::string cn = bytes(text(v, "client_nonce_hex")), sn = bytes(text(v, "server_nonce_hex"));
    check(text(v, "client_nonce_hex").size() == 32 && cn.size() == 16, "nonces travel as 32 hex digits, 16 bytes");
    int n_keys = 0, n_frames = 0;
    for (const auto& k : *v.find("derived_keys")->array) {
        proto::LinkAuth auth(key, true);
        std::string phase = text(k, "phase");
        std::string got = phase == "hello" ? auth.derive(text(k, "direction"), "hello", "", "")
                          : phase == "welcome" ? auth.derive(text(k, "direction"), "welcome", cn, "")
                                               : auth.derive(text(k, "direction"), "session", cn, sn);
        check(proto::to_hex(got) == text(k, "key_hex"), "derived key " + text(k, "direction") + "/" + phase);
        ++n_keys;
    }
    for (const auto& f : *v.find("frames")->array) {
        const std::string name = text(f, "name");
        const int type = static_cast<int>(f.find("type_byte")->number) & ~proto::kAuthFlag;
        const auto seq = static_cast<uint32_t>(f.find("seq")->number);
        const bool authed = f.find("authenticated")->boolean;
        const bool from_robot = text(f, "direction") == "r2c";
        const std::string phase = text(f, "phase");
        check(proto::type_name(type) && text(f, "type") == proto::type_name(type), name + ": type name");
        const std::string payload = bytes(text(f, "payload_hex"));
        // the sender's keys: nonces as they are when this frame is sent
        std::optional<proto::LinkAuth> tx;
        if (authed) {
            tx.emplace(key, from_robot);
            if (phase != "hello") tx->client_nonce = cn;
            if (phase == "session") tx->server_nonce = sn;
        }
        auto frame = proto::encode(type, seq, reinterpret_cast<const uint8_t*>(payload.data()), payload.size(),
                                   tx ? &*tx : nullptr);
        check(hex(frame) == text(f, "frame_hex"), name + ": encodes to frame_hex");
        // the receiver's keys: nonces as they are before this frame arrives
        std::optional<proto::LinkAuth> rx;
        if (authed) {
            rx.emplace(key, !from_robot);
            if (phase == "welcome" || phase == "session") rx->client_nonce = cn;
            if (phase == "session") rx->server_nonce = sn;
        }
        proto::Decoder dec(rx ? &*rx : nullptr);
        const std::string wire = bytes(text(f, "frame_hex"));
        auto items = dec.feed(reinterpret_cast<const uint8_t*>(wire.data()), wire.size());
        bool one = items.size() == 1 && items[0].kind == proto::Item::Frame;
        check(one, name + ": decodes to one frame" + (items.size() == 1 && !items[0].reason.empty() ? " (" + items[0].reason + ")" : ""));
        if (one) {
            check(items[0].type == type && items[0].seq == seq, name + ": type and sequence number");
            check(payload_of(items[0]) == text(f, "payload_hex"), name + ": decodes back to payload_hex");
        }
        if (authed && phase == "hello" && !from_robot) check(rx->client_nonce == cn, name + ": the robot takes the 16-byte nonce");
        // a flipped bit anywhere is refused
        std::string bad = wire;
        const size_t crc_at = bad.size() - 1 - (authed ? proto::kTagBytes : 0);   // a REJECT's tag is not checked
        bad[crc_at] = static_cast<char>(bad[crc_at] ^ 1);
        proto::Decoder dec2(rx ? &*rx : nullptr);
        if (rx) {  // fresh receiver state for the second decoder
            rx->client_nonce = (phase == "welcome" || phase == "session") ? cn : std::string();
        }
        auto bad_items = dec2.feed(reinterpret_cast<const uint8_t*>(bad.data()), bad.size());
        check(bad_items.size() == 1 && bad_items[0].kind == proto::Item::Rejected, name + ": a flipped bit is refused");
        ++n_frames;
    }
    check(n_keys >= 6 && n_frames >= 10, "the vectors cover every derived key and frame type");
    std::printf("{\"vectors\": \"%s\", \"derived_keys\": %d, \"frames\": %d, \"failures\": %d}\n", path, n_keys,
                n_frames, failures);
    return failures;
}
