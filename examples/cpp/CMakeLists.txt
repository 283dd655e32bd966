# The exported depth network in C++: libtorch loads depth.pt (python -m train.export),
# OpenCV reads the camera images and writes 16-bit depth PNGs (millimetres), and the
# normals come from articu::depth_to_normals through the dispatcher.
#   cmake -S examples/cpp -B build/example -DCMAKE_PREFIX_PATH="$(python -c 'import torch.utils; print(torch.utils.cmake_prefix_path)');<articu_ops install prefix>"
cmake_minimum_required(VERSION 3.25)
project(articu_depth_example LANGUAGES CXX)
set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
find_package(Torch REQUIRED)
find_package(OpenCV REQUIRED COMPONENTS core imgproc imgcodecs)
find_package(articu_ops 0.1 REQUIRED)
add_executable(depth_example depth_example.cpp)
# The example only reaches the ops through the dispatcher (no articu symbol referenced): keep the
# library linked so that its op registrations run at start-up (as torch does for libtorch_cpu).
target_link_libraries(depth_example PRIVATE "-Wl,--no-as-needed" articu::articu_ops "-Wl,--as-needed" torch ${OpenCV_LIBS})
target_include_directories(depth_example PRIVATE ${OpenCV_INCLUDE_DIRS})
set_target_properties(depth_example PROPERTIES BUILD_RPATH "${TORCH_INSTALL_PREFIX}/lib")
