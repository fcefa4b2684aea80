# One executable per test file, one CTest entry per file by default: the
# PoCL start-up, and the kernels that a file's cases share, are paid once.
#
# Two ways to make more entries, so that `ctest -j` balances the cores and
# no entry runs long:
# - clgraph_test_entries(<file> <suffix> <gtest filter> ...): entry
#   <file>.<suffix> runs the cases the filter names; the file's other cases
#   stay in entry <file>, so no case is left out by a split.
# - A gtest suite whose name ends in "Long" (Conv2dLong) holds exhaustive
#   sweeps and long runs: entry <file>.<suite>, labelled `long`, which the
#   default suite leaves out (scripts/run_tests.sh runs `ctest -LE long`;
#   --long runs every entry).
#
# The default suite's entries each stay under 2 minutes on 2 cores with
# PoCL's kernel cache empty (a new machine compiles every kernel), and time
# out at 3x that; a long entry gets CLGRAPH_LONG_TIMEOUT, or
# CLGRAPH_TIMEOUT_<entry> where set.
set(CLGRAPH_TEST_TIMEOUT 360)
set(CLGRAPH_LONG_TIMEOUT 1800)

function(clgraph_test_entries file)
  set(CLGRAPH_ENTRIES_${file} ${ARGN} PARENT_SCOPE)
endfunction()

# Splits of the default suite. Cases that build the same kernels stay in
# one entry: each entry compiles what it launches (PoCL compiles at launch,
# and keeps what it compiled in its cache for later processes).
clgraph_test_entries(test_conv
  in_place "Conv2d.*ReadingInPlace*:Conv2d.ConvsReadTheirSourceInPlaceWhereTheyCan"
  builds "Conv2d.CasesInOneGraphBuildAsBundles:Conv2d.StagedBuilds*"
  lanes "Conv2d.LaneByLane*"
  direct "Conv2d.DirectConvs*"
  double "Conv2d.DoubleMatches*:Conv2d.GradientsMatchFiniteDifferences:Conv2d.FloatMatchesDouble"
  larger "Conv2d.LargerShapes*:Conv2d.WeightGradientOverAll*"
  algorithms "Conv2d.EveryForcedAlgorithm*:Conv2d.AlgorithmsAreReported*")
# The cold starts (empty caches of their own) and the benchmarks apart from
# the training runs; eval and infer after them, on their kernels.
clgraph_test_entries(test_cli
  cold "Cli.TrainStages*:Cli.BuildHelper*:Cli.BenchConv*"
  eval "Cli.EvalAndInfer*")
# Whole jobs under mpirun (two ranks): the equivalence run, and the runs
# that lose a rank, apart from the rest.
clgraph_test_entries(test_distributed
  equal "Distributed.TwoRanks*"
  faults "Distributed.AKilled*:Distributed.AHung*")
# The op case table by mode: float builds against the references (the
# entry test_op_cases, with the coverage test), gradients in double, and
# float against double after both, on what they compiled.
clgraph_test_entries(test_op_cases
  gradient "Table/OpCaseGradient.*"
  double "Table/OpCaseFloatDouble.*")
clgraph_test_entries(test_matmul
  clblast "Matmul.CLBlast*:Matmul.GradientsThroughCLBlast:Matmul.BackendsAgree*")
# Whole training runs (each builds a MonoIndoor++ or Monodepth2 training
# graph): an entry or two each, so that the two cores share them.
clgraph_test_entries(test_train
  resume "Train.ResumeGivesTheSameLossesAsAnUninterruptedRun")
clgraph_test_entries(test_learning
  held_out "Learning.HeldOutDepthImprovesOnTheEmbeddedRoom")
clgraph_test_entries(test_convert
  train "Convert.TrainStartsFromConvertedImageNetWeights:Convert.RecordsTheModelConfiguration")

# A gtest run that selects no case passes: an entry whose filter has gone
# stale must fail instead.
set(CLGRAPH_NO_CASE_RAN "\\[==========\\] 0 tests from")

file(GLOB CLGRAPH_TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/test_*.cpp)
add_library(clgraph_test_util STATIC op_test_util.cpp op_reference.cpp op_cases.cpp)
target_link_libraries(clgraph_test_util PUBLIC clgraph_train GTest::gtest)
target_compile_definitions(clgraph_test_util PRIVATE CLGRAPH_TEST_SOURCE_DIR="${CMAKE_SOURCE_DIR}")
foreach(src ${CLGRAPH_TEST_SOURCES})
  get_filename_component(name ${src} NAME_WE)
  add_executable(${name} ${src})
  target_link_libraries(${name} PRIVATE clgraph_test_util GTest::gtest_main)
  target_compile_options(${name} PRIVATE ${CLGRAPH_WARNINGS} -Wno-conversion)
  set(env "CLGRAPH_SOURCE_DIR=${CMAKE_SOURCE_DIR};CLGRAPH_BINARY_DIR=${CMAKE_BINARY_DIR}")

  # One long entry per *Long suite.
  file(STRINGS ${src} long_lines REGEX "^TEST(_F|_P)?\\([A-Za-z0-9_]+Long,")
  set(long_suites "")
  foreach(line ${long_lines})
    string(REGEX REPLACE "^TEST(_F|_P)?\\(([A-Za-z0-9_]+Long),.*" "\\2" suite "${line}")
    list(APPEND long_suites ${suite})
  endforeach()
  list(REMOVE_DUPLICATES long_suites)
  foreach(suite ${long_suites})
    set(entry ${name}.${suite})
    add_test(NAME ${entry} COMMAND ${name} --gtest_brief=1 "--gtest_filter=${suite}.*")
    set(timeout ${CLGRAPH_LONG_TIMEOUT})
    if(DEFINED CLGRAPH_TIMEOUT_${entry})
      set(timeout ${CLGRAPH_TIMEOUT_${entry}})
    endif()
    set_tests_properties(${entry} PROPERTIES ENVIRONMENT "${env}" TIMEOUT ${timeout} LABELS long
                         FAIL_REGULAR_EXPRESSION "${CLGRAPH_NO_CASE_RAN}")
  endforeach()

  # The default suite: the named splits, then the rest of the file.
  set(rest "*Long.*")
  set(splits ${CLGRAPH_ENTRIES_${name}})
  list(LENGTH splits n)
  math(EXPR odd "${n} % 2")
  if(odd)
    message(FATAL_ERROR "clgraph_test_entries(${name}): expected pairs of a suffix and a gtest filter")
  endif()
  while(splits)
    list(POP_FRONT splits suffix filter)
    set(entry ${name}.${suffix})
    add_test(NAME ${entry} COMMAND ${name} --gtest_brief=1 "--gtest_filter=${filter}-*Long.*")
    set_tests_properties(${entry} PROPERTIES ENVIRONMENT "${env}" TIMEOUT ${CLGRAPH_TEST_TIMEOUT}
                         FAIL_REGULAR_EXPRESSION "${CLGRAPH_NO_CASE_RAN}")
    string(APPEND rest ":${filter}")
  endwhile()
  add_test(NAME ${name} COMMAND ${name} --gtest_brief=1 "--gtest_filter=-${rest}")
  set_tests_properties(${name} PROPERTIES ENVIRONMENT "${env}" TIMEOUT ${CLGRAPH_TEST_TIMEOUT}
                       FAIL_REGULAR_EXPRESSION "${CLGRAPH_NO_CASE_RAN}")
endforeach()

# The fuzz targets' bodies, without libFuzzer's entry point, and the option
# tables that the configuration target checks against.
file(GLOB CLGRAPH_FUZZ_SOURCES CONFIGURE_DEPENDS ${CMAKE_SOURCE_DIR}/fuzz/*.cpp)
target_sources(test_fuzz_regressions PRIVATE ${CLGRAPH_FUZZ_SOURCES})
target_link_libraries(test_fuzz_regressions PRIVATE clgraph_app)
target_link_libraries(test_config_keys PRIVATE clgraph_app)
# The kernels' declarations, read as the generator reads them.
target_link_libraries(test_kernel_signatures PRIVATE clgraph_kernel_decl)
target_compile_definitions(test_kernel_signatures PRIVATE CLGRAPH_TEST_SOURCE_DIR="${CMAKE_SOURCE_DIR}")

# Entries that launch the kernels of others start after them and find
# those in PoCL's cache: the direct convs' cases are test_conv's and
# test_conv.in_place's; eval and infer train on test_cli's kernels; the
# op cases' float-against-double runs the float and double kernels of the
# table's other two entries.
set_tests_properties(test_conv.direct PROPERTIES DEPENDS "test_conv;test_conv.in_place")
set_tests_properties(test_cli.eval PROPERTIES DEPENDS test_cli)
set_tests_properties(test_op_cases.double PROPERTIES DEPENDS "test_op_cases;test_op_cases.gradient")

# ctest -j starts the entries of highest COST first. CTest keeps the times
# of the last run in the build directory; a new one has none, and in name
# order a run could end on one long entry. COST: seconds, cold, 2 cores.
foreach(entry_cost test_learning.held_out:110 test_conv:100 test_crash:90 test_train.resume:80
                   test_train:70 test_cli:65 test_conv.double:60 test_convert:50 test_matmul.clblast:50
                   test_cli.eval:45 test_options:45 test_distributed.faults:45 test_convert.train:40
                   test_learning:40 test_distributed.equal:40 test_conv.in_place:40 test_conv.builds:40
                   test_distributed:35 test_loss:35 test_runtime:35 test_conv.larger:30 test_conv.lanes:25
                   test_parity:25 test_op_cases.gradient:45 test_op_cases.double:20 test_op_cases:15)
  string(REPLACE ":" ";" pair ${entry_cost})
  list(GET pair 0 entry)
  list(GET pair 1 cost)
  set_tests_properties(${entry} PROPERTIES COST ${cost})
endforeach()
