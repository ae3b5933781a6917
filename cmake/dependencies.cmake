# Locates or fetches the third-party pieces the core needs. Nothing third-party is committed.
#
#   Eigen 3      find_package(Eigen3); the PyPI build requirement cmeel-eigen provides it
#                (without build isolation and no Eigen installed: fetched, as below).
#   nanoflann    find_package(nanoflann) or HSURF_NANOFLANN_INCLUDE_DIR, else fetched.
#   ONNX Runtime headers only: HSURF_ONNXRUNTIME_ROOT (CMake variable or environment
#                variable) naming any ONNX Runtime distribution with headers, else fetched.
#                The library itself is loaded at run time (see cpp/src/ort_runtime.cpp).
#   doctest      (C++ tests only) find_package(doctest), else fetched.
#
# "Fetched" means Debian's -dev packages downloaded into HSURF_DEPS_CACHE
# (default ~/.cache/hsurf/build-deps) by cmake/fetch_debian_headers.py.

find_package(Python COMPONENTS Interpreter REQUIRED)

set(HSURF_DEBIAN_SUITE "trixie" CACHE STRING "Debian suite the header packages come from")
if(DEFINED ENV{HSURF_DEPS_CACHE})
  set(_hsurf_default_cache "$ENV{HSURF_DEPS_CACHE}")
elseif(DEFINED ENV{HOME})
  set(_hsurf_default_cache "$ENV{HOME}/.cache/hsurf/build-deps")
else()
  set(_hsurf_default_cache "${CMAKE_BINARY_DIR}/build-deps")
endif()
set(HSURF_DEPS_CACHE "${_hsurf_default_cache}" CACHE PATH "Where fetched headers are kept")

set(_hsurf_fetch_packages "")
function(hsurf_fetch_debian out_root)
  execute_process(
    COMMAND "${Python_EXECUTABLE}" "${PROJECT_SOURCE_DIR}/cmake/fetch_debian_headers.py"
            "${HSURF_DEPS_CACHE}" "${HSURF_DEBIAN_SUITE}" ${ARGN}
    OUTPUT_VARIABLE _root OUTPUT_STRIP_TRAILING_WHITESPACE
    RESULT_VARIABLE _rc)
  if(NOT _rc EQUAL 0)
    message(FATAL_ERROR "hsurf: could not fetch ${ARGN} (see the message above). "
      "Point the build at installed copies with HSURF_ONNXRUNTIME_ROOT / "
      "HSURF_NANOFLANN_INCLUDE_DIR instead.")
  endif()
  set(${out_root} "${_root}" PARENT_SCOPE)
endfunction()

# --- Eigen -------------------------------------------------------------------------------
# cmeel-eigen (a build requirement) installs Eigen under <site-packages>/cmeel.prefix. pip's
# isolated builds put it in an overlay folder that is on the build Python's sys.path but is
# not its purelib, so every sys.path entry is searched.
execute_process(
  COMMAND "${Python_EXECUTABLE}" -c
    "import os, sys; print(';'.join(p for p in (os.path.join(e, 'cmeel.prefix') for e in sys.path if e) if os.path.isdir(p)))"
  OUTPUT_VARIABLE _cmeel_prefixes OUTPUT_STRIP_TRAILING_WHITESPACE)
list(APPEND CMAKE_PREFIX_PATH ${_cmeel_prefixes})
find_package(Eigen3 3.3 QUIET NO_MODULE)

# --- ONNX Runtime headers ----------------------------------------------------------------
if(NOT HSURF_ONNXRUNTIME_ROOT AND DEFINED ENV{HSURF_ONNXRUNTIME_ROOT})
  set(HSURF_ONNXRUNTIME_ROOT "$ENV{HSURF_ONNXRUNTIME_ROOT}")
endif()
set(HSURF_ONNXRUNTIME_ROOT "${HSURF_ONNXRUNTIME_ROOT}" CACHE PATH
    "ONNX Runtime distribution whose headers to use (fetched from Debian if empty)")

# --- nanoflann ---------------------------------------------------------------------------
set(HSURF_NANOFLANN_INCLUDE_DIR "$ENV{HSURF_NANOFLANN_INCLUDE_DIR}" CACHE PATH
    "Folder holding nanoflann.hpp (found or fetched if empty)")
if(NOT HSURF_NANOFLANN_INCLUDE_DIR)
  find_package(nanoflann 1.5 QUIET CONFIG)
endif()

set(_need "")
if(NOT Eigen3_FOUND)
  list(APPEND _need libeigen3-dev)
endif()
if(NOT HSURF_ONNXRUNTIME_ROOT)
  list(APPEND _need libonnxruntime-dev)
endif()
if(NOT HSURF_NANOFLANN_INCLUDE_DIR AND NOT nanoflann_FOUND)
  list(APPEND _need libnanoflann-dev)
endif()
if(HSURF_BUILD_TESTS)
  find_package(doctest QUIET CONFIG)
  if(NOT doctest_FOUND)
    list(APPEND _need doctest-dev)
  endif()
endif()
if(_need)
  # One fetch for every missing package, including doctest when tests are built.
  if(HSURF_BUILD_TESTS AND NOT "doctest-dev" IN_LIST _need)
    list(APPEND _need doctest-dev)
  endif()
  hsurf_fetch_debian(_fetched ${_need})
  message(STATUS "hsurf: headers from Debian ${HSURF_DEBIAN_SUITE} (${_need}) in ${_fetched}")
endif()

if(NOT Eigen3_FOUND)
  add_library(Eigen3::Eigen INTERFACE IMPORTED)
  target_include_directories(Eigen3::Eigen SYSTEM INTERFACE "${_fetched}/usr/include/eigen3")
endif()

if(HSURF_ONNXRUNTIME_ROOT)
  find_path(HSURF_ORT_INCLUDE_DIR onnxruntime_cxx_api.h
    PATHS "${HSURF_ONNXRUNTIME_ROOT}"
    PATH_SUFFIXES include include/onnxruntime include/onnxruntime/core/session
    NO_DEFAULT_PATH)
else()
  set(HSURF_ORT_INCLUDE_DIR "${_fetched}/usr/include/onnxruntime")
endif()
if(NOT EXISTS "${HSURF_ORT_INCLUDE_DIR}/onnxruntime_cxx_api.h")
  message(FATAL_ERROR "hsurf: onnxruntime_cxx_api.h not found under HSURF_ONNXRUNTIME_ROOT="
    "'${HSURF_ONNXRUNTIME_ROOT}'")
endif()
add_library(hsurf_ort_headers INTERFACE)
target_include_directories(hsurf_ort_headers SYSTEM INTERFACE "${HSURF_ORT_INCLUDE_DIR}")
target_compile_definitions(hsurf_ort_headers INTERFACE ORT_API_MANUAL_INIT)

add_library(hsurf_nanoflann INTERFACE)
if(HSURF_NANOFLANN_INCLUDE_DIR)
  target_include_directories(hsurf_nanoflann SYSTEM INTERFACE "${HSURF_NANOFLANN_INCLUDE_DIR}")
elseif(nanoflann_FOUND)
  target_link_libraries(hsurf_nanoflann INTERFACE nanoflann::nanoflann)
else()
  target_include_directories(hsurf_nanoflann SYSTEM INTERFACE "${_fetched}/usr/include")
endif()

if(HSURF_BUILD_TESTS)
  add_library(hsurf_doctest INTERFACE)
  if(doctest_FOUND)
    target_link_libraries(hsurf_doctest INTERFACE doctest::doctest)
  else()
    target_include_directories(hsurf_doctest SYSTEM INTERFACE "${_fetched}/usr/include")
  endif()
endif()
