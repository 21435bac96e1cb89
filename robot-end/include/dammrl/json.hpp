// A small strict JSON reader and writer for the session frames of dammrl.robot/1.
//
// Strict like Python's json.loads (the reference): one value, UTF-8 only, no NaN or Infinity
// tokens, no control characters in strings, duplicate keys keep the last. Unlike a general
// library it keeps integers too large for a double as a value of their own (kind BigInt) so
// the robot can refuse them naming the field, as the Python robot does.
#pragma once

#include <cstdint>
#include <map>
#include <memory>
#include <stdexcept>
#include <string>
#include <vector>

namespace dammrl::json {

struct Value;
using Object = std::map<std::string, Value>;
using Array = std::vector<Value>;

enum class Kind { Null, Bool, Number, BigInt, String, List, Dict };

struct Value {
    Kind kind = Kind::Null;
    bool boolean = false;
    double number = 0.0;       // Number: the value; BigInt: 0
    bool integer = false;      // Number written without fraction or exponent
    int bigint_bits = 0;       // BigInt: bit length of the integer
    std::string text;          // String; BigInt: its digits
    std::shared_ptr<Array> array;
    std::shared_ptr<Object> object;

    static Value make_number(double x) { Value v; v.kind = Kind::Number; v.number = x; return v; }
    static Value make_string(std::string s) { Value v; v.kind = Kind::String; v.text = std::move(s); return v; }
    static Value make_bool(bool b) { Value v; v.kind = Kind::Bool; v.boolean = b; return v; }
    static Value make_array() { Value v; v.kind = Kind::List; v.array = std::make_shared<Array>(); return v; }
    static Value make_object() { Value v; v.kind = Kind::Dict; v.object = std::make_shared<Object>(); return v; }

    bool is_number() const { return kind == Kind::Number || kind == Kind::BigInt; }
    const Value* find(const std::string& key) const;   // Object member or nullptr
    Value& set(const std::string& key, Value v);        // Object member (inserted or replaced)
    void push(Value v) { array->push_back(std::move(v)); }
};

struct ParseError : std::runtime_error { using std::runtime_error::runtime_error; };

// Parse one JSON document; throws ParseError with the reason (and byte offset).
Value parse(const std::string& text);
// Serialise compactly with sorted keys (like json.dumps(sort_keys=True, separators=(",", ":"))).
std::string dump(const Value& v);
// Python's repr of a float ("1000000000.0", "1e-05", "nan", "inf").
std::string py_repr(double x);
// True when the bytes are valid UTF-8.
bool valid_utf8(const std::string& s);
// Python-style repr of a JSON value's type name ("int", "float", "str", "list", "dict", "bool", "NoneType").
std::string type_name(const Value& v);

}  // namespace dammrl::json
