# The C++ reference implementation of the robot end of dammrl.robot/1 (see docs/robot-end.md).
# Dependencies (Debian packages only): zlib (zlib1g-dev) for CRC-32, OpenSSL's libcrypto
# (libssl-dev) for HMAC-SHA256 and the nonces. JSON is a small strict reader of its own
# (src/json.cpp), see the docs for why.
cmake_minimum_required(VERSION 3.16)
project(dammrl_robot_end CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE RelWithDebInfo)
endif()
option(DAMMRL_SANITIZE "build with AddressSanitizer and UndefinedBehaviorSanitizer" OFF)

find_package(ZLIB REQUIRED)
find_package(OpenSSL REQUIRED COMPONENTS Crypto)
find_package(Threads REQUIRED)

add_compile_options(-Wall -Wextra -Werror -Wshadow -Wconversion -Wno-sign-conversion)
if(DAMMRL_SANITIZE)
  add_compile_options(-fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer)
  add_link_options(-fsanitize=address,undefined)
endif()

add_library(dammrl_robot_end STATIC
  src/json.cpp src/protocol.cpp src/servo.cpp src/limits.cpp src/tick.cpp src/link.cpp)
target_include_directories(dammrl_robot_end PUBLIC include)
target_link_libraries(dammrl_robot_end PUBLIC ZLIB::ZLIB OpenSSL::Crypto Threads::Threads)

add_library(dammrl_sim_pedal STATIC sim/pedal.cpp)
target_link_libraries(dammrl_sim_pedal PUBLIC dammrl_robot_end)

add_executable(dammrl-robot-sim sim/robot_sim_main.cpp)
target_link_libraries(dammrl-robot-sim PRIVATE dammrl_sim_pedal)

add_executable(bench_tick bench/bench_tick.cpp)
target_link_libraries(bench_tick PRIVATE dammrl_sim_pedal)

enable_testing()
add_executable(test_vectors tests/test_vectors.cpp)
target_link_libraries(test_vectors PRIVATE dammrl_robot_end)
add_executable(test_robot_end tests/test_robot_end.cpp)
target_link_libraries(test_robot_end PRIVATE dammrl_sim_pedal)
add_test(NAME robot_end COMMAND test_robot_end ${CMAKE_CURRENT_SOURCE_DIR}/tests)
# the golden vectors of docs/ where they exist, and the ones generated for these tests
add_test(NAME vectors COMMAND test_vectors "${CMAKE_CURRENT_SOURCE_DIR}/../docs/protocol-vectors.json"
                                           "${CMAKE_CURRENT_SOURCE_DIR}/tests/protocol-vectors.json")
