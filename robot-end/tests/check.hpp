// The one assertion of the C++ tests: a failed check is printed and counted, the test goes on.
#pragma once

#include <cstdio>
#include <string>

namespace dammrl::testing {

inline int failures = 0;

inline void check(bool ok, const std::string& what) {
    if (!ok) {
        std::fprintf(stderr, "FAIL: %s\n", what.c_str());
        ++failures;
    }
}

}  // namespace dammrl::testing
