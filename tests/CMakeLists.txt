# One executable per test file; each is one CTest entry so that the PoCL
# start-up is paid once per file, not once per test case.
file(GLOB CLGRAPH_TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/test_*.cpp)
add_library(clgraph_test_util STATIC op_test_util.cpp)
target_link_libraries(clgraph_test_util PUBLIC clgraph_train GTest::gtest)
target_compile_definitions(clgraph_test_util PRIVATE CLGRAPH_TEST_SOURCE_DIR="${CMAKE_SOURCE_DIR}")
foreach(src ${CLGRAPH_TEST_SOURCES})
  get_filename_component(name ${src} NAME_WE)
  add_executable(${name} ${src})
  target_link_libraries(${name} PRIVATE clgraph_test_util GTest::gtest_main)
  target_compile_options(${name} PRIVATE ${CLGRAPH_WARNINGS} -Wno-conversion)
  add_test(NAME ${name} COMMAND ${name} --gtest_brief=1)
  set_tests_properties(${name} PROPERTIES
    ENVIRONMENT "CLGRAPH_SOURCE_DIR=${CMAKE_SOURCE_DIR};CLGRAPH_BINARY_DIR=${CMAKE_BINARY_DIR}"
    TIMEOUT 900)
endforeach()
