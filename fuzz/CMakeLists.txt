# libFuzzer targets, one per input format (docs/fuzzing.md). Configured by
# -DCLGRAPH_FUZZ=ON with clang, which builds every library with ASan, UBSan
# and the fuzzer's coverage; scripts/fuzz.sh configures, builds and runs.
add_library(clgraph_fuzz_input STATIC fuzz_input.cpp fuzz_dataset.cpp)
target_link_libraries(clgraph_fuzz_input PUBLIC clgraph_train)

foreach(target safetensors npy intrinsics dvmvs tum euroc index_files image config)
  add_executable(fuzz_${target} fuzz_${target}.cpp)
  target_link_libraries(fuzz_${target} PRIVATE clgraph_fuzz_input)
  target_link_options(fuzz_${target} PRIVATE -fsanitize=fuzzer)
  target_compile_definitions(fuzz_${target} PRIVATE CLGRAPH_FUZZ_ENTRY)
endforeach()
# The configuration file's checks live in the program's option tables.
target_link_libraries(fuzz_config PRIVATE clgraph_app)
