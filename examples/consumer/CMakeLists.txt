# A downstream C++ project: find the installed articu_ops package and call an op.
#   cmake -S examples/consumer -B build/consumer -DCMAKE_PREFIX_PATH="<articu_ops prefix>;<torch cmake prefix>"
cmake_minimum_required(VERSION 3.25)
project(articu_consumer LANGUAGES CXX)
set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
find_package(articu_ops 0.1 REQUIRED)
add_executable(consumer consumer.cpp)
target_link_libraries(consumer PRIVATE articu::articu_ops)
set_target_properties(consumer PROPERTIES BUILD_RPATH "${TORCH_INSTALL_PREFIX}/lib")
