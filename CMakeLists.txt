# C++ build of the articu ops: shared library articu::articu_ops against the
# venv's libtorch, plus GoogleTest suites under tests/cpp. The Python extension
# is built by setup.py; both read the source list csrc/SOURCES.
cmake_minimum_required(VERSION 3.25)
project(articu_ops VERSION 0.1.0 LANGUAGES CXX)

include(CheckLanguage)
include(GNUInstallDirs)
include(CMakePackageConfigHelpers)

if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)  # -O3, as setup.py
endif()

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
# STRING, not FILEPATH: a bare name such as "python3" is looked up on PATH
# below rather than turned into a path under the build directory.
set(ARTICU_PYTHON "${CMAKE_SOURCE_DIR}/.venv/bin/python" CACHE STRING "Python whose torch to build against")
option(ARTICU_BUILD_TESTS "Build the C++ tests (tests/cpp)" ON)

check_language(CUDA)
if(CMAKE_CUDA_COMPILER)
  set(_articu_cuda_default ON)
else()
  set(_articu_cuda_default OFF)
endif()
option(ARTICU_WITH_CUDA "Build the CUDA kernels" ${_articu_cuda_default})
if(ARTICU_WITH_CUDA AND NOT CMAKE_CUDA_COMPILER)
  message(FATAL_ERROR "ARTICU_WITH_CUDA=ON but no CUDA compiler found (put nvcc on PATH or set CUDACXX)")
endif()

find_program(ARTICU_CCACHE ccache)
if(ARTICU_CCACHE)
  set(CMAKE_CXX_COMPILER_LAUNCHER "${ARTICU_CCACHE}")
  set(CMAKE_CUDA_COMPILER_LAUNCHER "${ARTICU_CCACHE}")
endif()

# ---- source list: csrc/SOURCES, the file setup.py reads ---------------------
set_property(DIRECTORY APPEND PROPERTY CMAKE_CONFIGURE_DEPENDS "${CMAKE_CURRENT_SOURCE_DIR}/csrc/SOURCES")
file(STRINGS "${CMAKE_CURRENT_SOURCE_DIR}/csrc/SOURCES" _articu_lines)
set(_articu_section "")
set(ARTICU_SOURCES_cpu "")
set(ARTICU_SOURCES_cuda "")
foreach(_line IN LISTS _articu_lines)
  string(STRIP "${_line}" _line)
  if(_line STREQUAL "" OR _line MATCHES "^#")
    continue()
  elseif(_line MATCHES "^\\[(.*)\\]$")
    set(_articu_section "${CMAKE_MATCH_1}")
    if(NOT _articu_section MATCHES "^(cpu|cuda)$")
      message(FATAL_ERROR "csrc/SOURCES: unknown section [${_articu_section}]")
    endif()
  elseif(_articu_section STREQUAL "")
    message(FATAL_ERROR "csrc/SOURCES: '${_line}' is outside any section")
  else()
    list(APPEND ARTICU_SOURCES_${_articu_section} "${CMAKE_CURRENT_SOURCE_DIR}/${_line}")
  endif()
endforeach()

# ---- libtorch from the venv ---------------------------------------------------
if(NOT IS_ABSOLUTE "${ARTICU_PYTHON}")  # e.g. "python3": FindPython wants a path
  find_program(_articu_python_path "${ARTICU_PYTHON}" REQUIRED)
  set(ARTICU_PYTHON "${_articu_python_path}")
endif()
execute_process(
  COMMAND "${ARTICU_PYTHON}" -c "import torch.utils; print(torch.utils.cmake_prefix_path, end='')"
  OUTPUT_VARIABLE _torch_prefix RESULT_VARIABLE _rc)
if(NOT _rc EQUAL 0)
  message(FATAL_ERROR "Cannot import torch with ARTICU_PYTHON=${ARTICU_PYTHON} (run scripts/setup.sh first?)")
endif()
list(APPEND CMAKE_PREFIX_PATH "${_torch_prefix}")

# The CUDA wheel's Caffe2Config always enables CUDA and turns
# TORCH_CUDA_ARCH_LIST into -gencode flags in CMAKE_CUDA_FLAGS; unset and with
# no GPU it detects nothing and emits every common arch. Pin one arch here.
if(NOT DEFINED TORCH_CUDA_ARCH_LIST)
  if(DEFINED ENV{TORCH_CUDA_ARCH_LIST} AND NOT "$ENV{TORCH_CUDA_ARCH_LIST}" STREQUAL "")
    set(TORCH_CUDA_ARCH_LIST "$ENV{TORCH_CUDA_ARCH_LIST}")
  else()
    set(TORCH_CUDA_ARCH_LIST "9.0")
  endif()
endif()
string(REPLACE " " ";" TORCH_CUDA_ARCH_LIST "${TORCH_CUDA_ARCH_LIST}")

# Caffe2Config looks up a Python (to hash libnvrtc); make it the venv's.
set(Python_EXECUTABLE "${ARTICU_PYTHON}")
# Expected warnings from it: CMAKE_CUDA_ARCHITECTURES (enable_language(CUDA)
# defines it before Torch looks) and "kineto not found" (not in the wheel).
find_package(Torch REQUIRED)

if(ARTICU_WITH_CUDA)
  # Torch's cmake resets CMAKE_CUDA_ARCHITECTURES (to OFF) and adds its own
  # -gencode flags: drop those and express the same list the CMake way, so
  # each .cu compiles once per requested arch. "9.0" -> 90-real, "9.0+PTX" -> 90.
  string(REGEX REPLACE "-gencode[ =]+arch=[^ ]+" "" CMAKE_CUDA_FLAGS "${CMAKE_CUDA_FLAGS}")
  set(CMAKE_CUDA_ARCHITECTURES "")
  foreach(_arch IN LISTS TORCH_CUDA_ARCH_LIST)
    if(NOT _arch MATCHES "^([0-9]+)\\.([0-9]+)([af]?)(\\+PTX)?$")
      message(FATAL_ERROR "Unsupported TORCH_CUDA_ARCH_LIST entry '${_arch}'")
    endif()
    if(CMAKE_MATCH_4)
      list(APPEND CMAKE_CUDA_ARCHITECTURES "${CMAKE_MATCH_1}${CMAKE_MATCH_2}${CMAKE_MATCH_3}")
    else()
      list(APPEND CMAKE_CUDA_ARCHITECTURES "${CMAKE_MATCH_1}${CMAKE_MATCH_2}${CMAKE_MATCH_3}-real")
    endif()
  endforeach()
  message(STATUS "articu_ops: CUDA on, CMAKE_CUDA_ARCHITECTURES=${CMAKE_CUDA_ARCHITECTURES}")
else()
  message(STATUS "articu_ops: CUDA off")
endif()

# ICP: Eigen and nanoflann, header-only (Debian libeigen3-dev, libnanoflann-dev).
find_package(Eigen3 3.3 REQUIRED NO_MODULE)
find_path(NANOFLANN_INCLUDE_DIR nanoflann.hpp REQUIRED)

# ---- the library --------------------------------------------------------------
add_library(articu_ops SHARED ${ARTICU_SOURCES_cpu})
add_library(articu::articu_ops ALIAS articu_ops)
if(ARTICU_WITH_CUDA)
  target_sources(articu_ops PRIVATE ${ARTICU_SOURCES_cuda})
  target_compile_definitions(articu_ops PRIVATE ARTICU_WITH_CUDA)
  target_compile_options(articu_ops PRIVATE $<$<COMPILE_LANGUAGE:CUDA>:--expt-relaxed-constexpr -lineinfo>)
  set_target_properties(articu_ops PROPERTIES CUDA_STANDARD 17 CUDA_STANDARD_REQUIRED ON)
endif()
# The installed library keeps the RPATH to libtorch's directory: it only
# works with the torch it was built against anyway.
set_target_properties(articu_ops PROPERTIES VERSION ${PROJECT_VERSION} SOVERSION ${PROJECT_VERSION_MAJOR}
  INSTALL_RPATH "${TORCH_INSTALL_PREFIX}/lib" INSTALL_RPATH_USE_LINK_PATH ON)
target_include_directories(articu_ops
  PUBLIC $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/csrc/include> $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}>
  PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/csrc ${NANOFLANN_INCLUDE_DIR})
target_compile_definitions(articu_ops PRIVATE $<$<COMPILE_LANGUAGE:CXX>:AT_PARALLEL_OPENMP>)
target_compile_options(articu_ops PRIVATE $<$<COMPILE_LANGUAGE:CXX>:-fopenmp -Wall>)
# Plain -fopenmp as setup.py does, not OpenMP::OpenMP_CXX: that names gcc's
# libgomp by path, which clashes with the libgomp.so.1 torch/lib ships (the
# one loaded at run time, by soname, either way).
target_link_options(articu_ops PRIVATE -fopenmp)
# Public: articu/icp.h includes Eigen.
target_link_libraries(articu_ops PUBLIC torch Eigen3::Eigen)

# ---- install / export: find_package(articu_ops) + articu::articu_ops ---------
install(TARGETS articu_ops EXPORT articu_opsTargets
  LIBRARY DESTINATION ${CMAKE_INSTALL_LIBDIR}
  ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR}
  RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
install(DIRECTORY csrc/include/ DESTINATION ${CMAKE_INSTALL_INCLUDEDIR})
set(ARTICU_CMAKE_DIR ${CMAKE_INSTALL_LIBDIR}/cmake/articu_ops)
install(EXPORT articu_opsTargets NAMESPACE articu:: DESTINATION ${ARTICU_CMAKE_DIR})
# The config finds Torch again (hinted at the one built against) since the
# exported target links the imported target `torch`.
file(WRITE ${CMAKE_CURRENT_BINARY_DIR}/articu_opsConfig.cmake.in [=[
@PACKAGE_INIT@
include(CMakeFindDependencyMacro)
if(NOT TARGET torch)
  find_dependency(Torch HINTS "@Torch_DIR@")
endif()
find_dependency(Eigen3 3.3 NO_MODULE)
include("${CMAKE_CURRENT_LIST_DIR}/articu_opsTargets.cmake")
set(articu_ops_WITH_CUDA @ARTICU_WITH_CUDA@)
check_required_components(articu_ops)
]=])
configure_package_config_file(${CMAKE_CURRENT_BINARY_DIR}/articu_opsConfig.cmake.in
  ${CMAKE_CURRENT_BINARY_DIR}/articu_opsConfig.cmake INSTALL_DESTINATION ${ARTICU_CMAKE_DIR})
write_basic_package_version_file(${CMAKE_CURRENT_BINARY_DIR}/articu_opsConfigVersion.cmake
  COMPATIBILITY SameMinorVersion)
install(FILES ${CMAKE_CURRENT_BINARY_DIR}/articu_opsConfig.cmake ${CMAKE_CURRENT_BINARY_DIR}/articu_opsConfigVersion.cmake
  DESTINATION ${ARTICU_CMAKE_DIR})

# ---- tests --------------------------------------------------------------------
if(ARTICU_BUILD_TESTS)
  enable_testing()
  # Debian's libgtest-dev, else a googletest source tree (machines without it
  # can carry one, e.g. a copy of /usr/src/googletest).
  set(ARTICU_GTEST_SOURCE_DIR "/usr/src/googletest" CACHE PATH "googletest sources, used when GTest is not installed")
  find_package(GTest QUIET)
  if(NOT GTest_FOUND)
    if(NOT EXISTS "${ARTICU_GTEST_SOURCE_DIR}/CMakeLists.txt")
      message(FATAL_ERROR "GoogleTest not found: install libgtest-dev or set ARTICU_GTEST_SOURCE_DIR")
    endif()
    set(INSTALL_GTEST OFF CACHE BOOL "" FORCE)
    set(BUILD_GMOCK OFF CACHE BOOL "" FORCE)
    add_subdirectory("${ARTICU_GTEST_SOURCE_DIR}" "${CMAKE_CURRENT_BINARY_DIR}/googletest" EXCLUDE_FROM_ALL)
    if(NOT TARGET GTest::gtest)
      add_library(GTest::gtest ALIAS gtest)
      add_library(GTest::gtest_main ALIAS gtest_main)
    endif()
  endif()
  include(GoogleTest)
  file(GLOB ARTICU_TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/tests/cpp/*.cpp)
  add_executable(articu_cpp_tests ${ARTICU_TEST_SOURCES})
  # The test reads header maths straight from csrc/include; the expected
  # build_info comes from CMake's view of the build, not from the library.
  if(ARTICU_WITH_CUDA)
    set(_articu_expect_cuda "${CUDAToolkit_VERSION_MAJOR}.${CUDAToolkit_VERSION_MINOR}")
  else()
    set(_articu_expect_cuda "none")
  endif()
  target_compile_definitions(articu_cpp_tests PRIVATE
    ARTICU_EXPECT_TORCH_VERSION="${Torch_VERSION}" ARTICU_EXPECT_CUDA="${_articu_expect_cuda}"
    ARTICU_EXPECT_CUDA_KERNELS=$<BOOL:${ARTICU_WITH_CUDA}>)
  target_link_libraries(articu_cpp_tests PRIVATE articu::articu_ops GTest::gtest GTest::gtest_main)
  # PRE_TEST: list the tests when ctest runs, so a build never executes them.
  gtest_discover_tests(articu_cpp_tests DISCOVERY_MODE PRE_TEST DISCOVERY_TIMEOUT 60)
endif()
