#include "dammrl/json.hpp"

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <algorithm>

namespace dammrl::json {

const Value* Value::find(const std::string& key) const {
    if (kind != Kind::Dict) return nullptr;
    auto it = object->find(key);
    return it == object->end() ? nullptr : &it->second;
}

Value& Value::set(const std::string& key, Value v) { return (*object)[key] = std::move(v); }

bool valid_utf8(const std::string& s) {
    size_t i = 0, n = s.size();
    while (i < n) {
        unsigned char c = static_cast<unsigned char>(s[i]);
        int len = c < 0x80 ? 1 : (c >> 5) == 0x6 ? 2 : (c >> 4) == 0xE ? 3 : (c >> 3) == 0x1E ? 4 : 0;
        if (len == 0 || i + len > n) return false;
        uint32_t cp = len == 1 ? c : len == 2 ? (c & 0x1F) : len == 3 ? (c & 0x0F) : (c & 0x07);
        for (int k = 1; k < len; ++k) {
            unsigned char d = static_cast<unsigned char>(s[i + k]);
            if ((d >> 6) != 0x2) return false;
            cp = (cp << 6) | (d & 0x3F);
        }
        static const uint32_t min_cp[5] = {0, 0, 0x80, 0x800, 0x10000};
        if (cp < min_cp[len] || cp > 0x10FFFF || (cp >= 0xD800 && cp <= 0xDFFF)) return false;
        i += len;
    }
    return true;
}

namespace {

class Parser {
public:
    explicit Parser(const std::string& s) : s_(s) {}

    Value document() {
        Value v = value(0);
        ws();
        if (p_ != s_.size()) fail("extra data");
        return v;
    }

private:
    const std::string& s_;
    size_t p_ = 0;

    [[noreturn]] void fail(const std::string& why) const {
        throw ParseError(why + " at byte " + std::to_string(p_));
    }
    void ws() {
        while (p_ < s_.size() && (s_[p_] == ' ' || s_[p_] == '\t' || s_[p_] == '\n' || s_[p_] == '\r')) ++p_;
    }
    bool literal(const char* word) {
        size_t n = std::strlen(word);
        if (s_.compare(p_, n, word) == 0) { p_ += n; return true; }
        return false;
    }
    Value value(int depth) {
        if (depth > 64) fail("nesting too deep");
        ws();
        if (p_ >= s_.size()) fail("expecting value");
        char c = s_[p_];
        if (c == '{') return object(depth);
        if (c == '[') return array(depth);
        if (c == '"') return Value::make_string(string());
        if (literal("true")) return Value::make_bool(true);
        if (literal("false")) return Value::make_bool(false);
        if (literal("null")) return Value();
        if (c == '-' || (c >= '0' && c <= '9')) return number();
        fail("expecting value");   // NaN, Infinity and anything else
    }
    Value object(int depth) {
        Value v = Value::make_object();
        ++p_;
        ws();
        if (p_ < s_.size() && s_[p_] == '}') { ++p_; return v; }
        for (;;) {
            ws();
            if (p_ >= s_.size() || s_[p_] != '"') fail("expecting property name enclosed in double quotes");
            std::string key = string();
            ws();
            if (p_ >= s_.size() || s_[p_] != ':') fail("expecting ':' delimiter");
            ++p_;
            v.set(key, value(depth + 1));
            ws();
            if (p_ < s_.size() && s_[p_] == ',') { ++p_; continue; }
            if (p_ < s_.size() && s_[p_] == '}') { ++p_; return v; }
            fail("expecting ',' delimiter");
        }
    }
    Value array(int depth) {
        Value v = Value::make_array();
        ++p_;
        ws();
        if (p_ < s_.size() && s_[p_] == ']') { ++p_; return v; }
        for (;;) {
            v.push(value(depth + 1));
            ws();
            if (p_ < s_.size() && s_[p_] == ',') { ++p_; continue; }
            if (p_ < s_.size() && s_[p_] == ']') { ++p_; return v; }
            fail("expecting ',' delimiter");
        }
    }
    static void utf8(std::string& out, uint32_t cp) {
        if (cp < 0x80) out += static_cast<char>(cp);
        else if (cp < 0x800) { out += static_cast<char>(0xC0 | (cp >> 6)); out += static_cast<char>(0x80 | (cp & 0x3F)); }
        else if (cp < 0x10000) {
            out += static_cast<char>(0xE0 | (cp >> 12)); out += static_cast<char>(0x80 | ((cp >> 6) & 0x3F));
            out += static_cast<char>(0x80 | (cp & 0x3F));
        } else {
            out += static_cast<char>(0xF0 | (cp >> 18)); out += static_cast<char>(0x80 | ((cp >> 12) & 0x3F));
            out += static_cast<char>(0x80 | ((cp >> 6) & 0x3F)); out += static_cast<char>(0x80 | (cp & 0x3F));
        }
    }
    uint32_t hex4() {
        if (p_ + 4 > s_.size()) fail("invalid \\uXXXX escape");
        uint32_t v = 0;
        for (int i = 0; i < 4; ++i) {
            char c = s_[p_++];
            v <<= 4;
            if (c >= '0' && c <= '9') v |= c - '0';
            else if (c >= 'a' && c <= 'f') v |= c - 'a' + 10;
            else if (c >= 'A' && c <= 'F') v |= c - 'A' + 10;
            else fail("invalid \\uXXXX escape");
        }
        return v;
    }
    std::string string() {
        ++p_;
        std::string out;
        for (;;) {
            if (p_ >= s_.size()) fail("unterminated string");
            char c = s_[p_++];
            if (c == '"') return out;
            if (static_cast<unsigned char>(c) < 0x20) fail("invalid control character in string");
            if (c != '\\') { out += c; continue; }
            if (p_ >= s_.size()) fail("unterminated string");
            char e = s_[p_++];
            switch (e) {
                case '"': out += '"'; break;
                case '\\': out += '\\'; break;
                case '/': out += '/'; break;
                case 'b': out += '\b'; break;
                case 'f': out += '\f'; break;
                case 'n': out += '\n'; break;
                case 'r': out += '\r'; break;
                case 't': out += '\t'; break;
                case 'u': {
                    uint32_t cp = hex4();
                    if (cp >= 0xD800 && cp < 0xDC00 && s_.compare(p_, 2, "\\u") == 0) {
                        size_t save = p_;
                        p_ += 2;
                        uint32_t lo = hex4();
                        if (lo >= 0xDC00 && lo < 0xE000) cp = 0x10000 + ((cp - 0xD800) << 10) + (lo - 0xDC00);
                        else p_ = save;
                    }
                    utf8(out, cp);
                    break;
                }
                default: fail("invalid escape");
            }
        }
    }
    Value number() {
        size_t start = p_;
        if (s_[p_] == '-') ++p_;
        if (p_ >= s_.size() || !(s_[p_] >= '0' && s_[p_] <= '9')) fail("expecting value");
        if (s_[p_] == '0') ++p_;
        else while (p_ < s_.size() && s_[p_] >= '0' && s_[p_] <= '9') ++p_;
        bool integer = true;
        if (p_ < s_.size() && s_[p_] == '.') {
            size_t q = p_ + 1;
            if (q < s_.size() && s_[q] >= '0' && s_[q] <= '9') {
                integer = false;
                p_ = q;
                while (p_ < s_.size() && s_[p_] >= '0' && s_[p_] <= '9') ++p_;
            }
        }
        if (p_ < s_.size() && (s_[p_] == 'e' || s_[p_] == 'E')) {
            size_t q = p_ + 1;
            if (q < s_.size() && (s_[q] == '+' || s_[q] == '-')) ++q;
            if (q < s_.size() && s_[q] >= '0' && s_[q] <= '9') {
                integer = false;
                p_ = q;
                while (p_ < s_.size() && s_[p_] >= '0' && s_[p_] <= '9') ++p_;
            }
        }
        std::string tok = s_.substr(start, p_ - start);
        Value v;
        double x = std::strtod(tok.c_str(), nullptr);
        if (integer && !std::isfinite(x)) {      // an integer beyond any double: kept, refused by the checks
            v.kind = Kind::BigInt;
            v.text = tok;
            size_t digits = tok.size() - (tok[0] == '-' ? 1 : 0);
            v.bigint_bits = static_cast<int>(std::ceil(static_cast<double>(digits) * 3.321928094887362));
            return v;
        }
        if (!std::isfinite(x)) x = tok[0] == '-' ? -HUGE_VAL : HUGE_VAL;   // Python: float('1e999') is inf
        v.kind = Kind::Number;
        v.number = x;
        v.integer = integer;
        return v;
    }
};

void dump_string(std::string& out, const std::string& s) {
    out += '"';
    for (unsigned char c : s) {
        switch (c) {
            case '"': out += "\\\""; break;
            case '\\': out += "\\\\"; break;
            case '\n': out += "\\n"; break;
            case '\r': out += "\\r"; break;
            case '\t': out += "\\t"; break;
            case '\b': out += "\\b"; break;
            case '\f': out += "\\f"; break;
            default:
                if (c < 0x20) {
                    char buf[8];
                    std::snprintf(buf, sizeof buf, "\\u%04x", c);
                    out += buf;
                } else {
                    out += static_cast<char>(c);
                }
        }
    }
    out += '"';
}

void dump_number(std::string& out, const Value& v) {
    char buf[40];
    if (v.integer && std::fabs(v.number) < 9.007199254740992e15) {
        std::snprintf(buf, sizeof buf, "%.0f", v.number);
        out += buf;
        return;
    }
    int prec = 1;                                      // the fewest digits that read back exactly (Python's repr)
    for (; prec < 17; ++prec) {
        std::snprintf(buf, sizeof buf, "%.*e", prec - 1, v.number);
        if (std::strtod(buf, nullptr) == v.number) break;
    }
    std::snprintf(buf, sizeof buf, "%.*e", prec - 1, v.number);
    int exp10 = std::atoi(std::strchr(buf, 'e') + 1);
    if (exp10 >= -4 && exp10 < 16) {                   // fixed notation, as repr() writes it
        std::snprintf(buf, sizeof buf, "%.*f", std::max(prec - 1 - exp10, 0), v.number);
        out += buf;
        if (!std::strchr(buf, '.')) out += ".0";
    } else {
        out += buf;
    }
}

void dump_into(std::string& out, const Value& v) {
    switch (v.kind) {
        case Kind::Null: out += "null"; break;
        case Kind::Bool: out += v.boolean ? "true" : "false"; break;
        case Kind::Number:
            if (!std::isfinite(v.number)) throw ParseError("non-finite number in JSON output");
            dump_number(out, v);
            break;
        case Kind::BigInt: out += v.text; break;
        case Kind::String: dump_string(out, v.text); break;
        case Kind::List: {
            out += '[';
            bool first = true;
            for (const auto& e : *v.array) { if (!first) out += ','; first = false; dump_into(out, e); }
            out += ']';
            break;
        }
        case Kind::Dict: {
            out += '{';
            bool first = true;
            for (const auto& kv : *v.object) {
                if (!first) out += ',';
                first = false;
                dump_string(out, kv.first);
                out += ':';
                dump_into(out, kv.second);
            }
            out += '}';
            break;
        }
    }
}

}  // namespace

Value parse(const std::string& text) { return Parser(text).document(); }

std::string py_repr(double x) {
    if (std::isnan(x)) return "nan";
    if (std::isinf(x)) return x > 0 ? "inf" : "-inf";
    std::string out;
    dump_number(out, Value::make_number(x));
    return out;
}

std::string dump(const Value& v) {
    std::string out;
    dump_into(out, v);
    return out;
}

std::string type_name(const Value& v) {
    switch (v.kind) {
        case Kind::Null: return "NoneType";
        case Kind::Bool: return "bool";
        case Kind::Number: return v.integer ? "int" : "float";
        case Kind::BigInt: return "int";
        case Kind::String: return "str";
        case Kind::List: return "list";
        case Kind::Dict: return "dict";
    }
    return "?";
}

}  // namespace dammrl::json
