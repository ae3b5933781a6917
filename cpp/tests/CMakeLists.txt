add_executable(hsurf_core_tests main.cpp test_cloud.cpp test_knn.cpp test_patches.cpp
               test_smoothing.cpp test_fast_mode.cpp)
target_link_libraries(hsurf_core_tests PRIVATE hsurf_core hsurf_doctest)
add_test(NAME hsurf_core_tests COMMAND hsurf_core_tests)
