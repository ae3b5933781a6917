cmake_minimum_required(VERSION 3.20)
project(hsurf VERSION 0.1.0 LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

option(HSURF_BUILD_PYTHON "Build the Python extension hsurf._engine" ON)
option(HSURF_BUILD_TESTS "Build the C++ unit tests (doctest)" OFF)
option(HSURF_NATIVE_ARCH "Compile for the build machine's CPU (-march=native)" OFF)
option(HSURF_SANITIZE "Build with AddressSanitizer and UndefinedBehaviorSanitizer" OFF)

include(cmake/dependencies.cmake)

add_library(hsurf_core STATIC
  cpp/src/cloud.cpp
  cpp/src/knn.cpp
  cpp/src/patches.cpp
  cpp/src/run_control.cpp
  cpp/src/ort_runtime.cpp
  cpp/src/model.cpp
  cpp/src/engine.cpp
  cpp/src/fast_mode.cpp
  cpp/src/smoothing.cpp)
target_include_directories(hsurf_core PUBLIC cpp/include)
target_link_libraries(hsurf_core PUBLIC Eigen3::Eigen hsurf_nanoflann hsurf_ort_headers ${CMAKE_DL_LIBS})
find_package(Threads REQUIRED)
target_link_libraries(hsurf_core PUBLIC Threads::Threads)
target_compile_options(hsurf_core PRIVATE -Wall -Wextra)
if(HSURF_NATIVE_ARCH)
  target_compile_options(hsurf_core PRIVATE -march=native)
endif()
if(HSURF_SANITIZE)
  target_compile_options(hsurf_core PUBLIC -fsanitize=address,undefined -fno-omit-frame-pointer)
  target_link_options(hsurf_core PUBLIC -fsanitize=address,undefined)
endif()

if(HSURF_BUILD_PYTHON)
  find_package(Python COMPONENTS Interpreter Development.Module REQUIRED)
  find_package(pybind11 CONFIG REQUIRED)
  pybind11_add_module(_engine cpp/bindings/module.cpp)
  target_link_libraries(_engine PRIVATE hsurf_core)
  install(TARGETS _engine DESTINATION hsurf)
endif()

if(HSURF_BUILD_TESTS)
  enable_testing()
  add_subdirectory(cpp/tests)
endif()
