cmake_minimum_required(VERSION 3.22)
project(clgraph LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

option(CLGRAPH_SANITIZE "Build with AddressSanitizer and UndefinedBehaviorSanitizer" OFF)
option(CLGRAPH_WERROR "Treat warnings in project code as errors" OFF)

set(CLGRAPH_WARNINGS -Wall -Wextra -Wpedantic -Wshadow -Wconversion -Wno-sign-conversion)
# GCC 12 reports -Wrestrict inside libstdc++ for "literal" + std::string at -O2
# (GCC bug 105651), a false positive in code that is not ours.
if(CMAKE_CXX_COMPILER_ID STREQUAL "GNU" AND CMAKE_CXX_COMPILER_VERSION VERSION_LESS 13)
  list(APPEND CLGRAPH_WARNINGS -Wno-restrict)
endif()
if(CLGRAPH_WERROR)
  list(APPEND CLGRAPH_WARNINGS -Werror)
endif()
option(CLGRAPH_FUZZ "Build the libFuzzer targets of fuzz/ (clang; every library under ASan and UBSan)" OFF)
if(CLGRAPH_FUZZ)
  if(NOT CMAKE_CXX_COMPILER_ID STREQUAL "Clang")
    message(FATAL_ERROR "CLGRAPH_FUZZ needs clang (libFuzzer): configure with -DCMAKE_CXX_COMPILER=clang++-16 "
                        "(scripts/fuzz.sh does)")
  endif()
  add_compile_options(-fsanitize=fuzzer-no-link,address,undefined -fno-sanitize-recover=undefined
                      -fno-omit-frame-pointer -g)
  add_link_options(-fsanitize=address,undefined)
endif()
if(CLGRAPH_SANITIZE)
  add_compile_options(-fsanitize=address,undefined -fno-omit-frame-pointer -fno-sanitize-recover=undefined)
  add_link_options(-fsanitize=address,undefined)
endif()

find_package(OpenCL REQUIRED)
find_package(Threads REQUIRED)
find_package(nlohmann_json REQUIRED)
find_package(GTest REQUIRED)
find_library(CLBLAST_LIBRARY clblast REQUIRED)
find_path(CLBLAST_INCLUDE_DIR clblast.h REQUIRED)
find_package(OpenCV REQUIRED COMPONENTS core imgproc imgcodecs videoio calib3d)
find_package(Eigen3 REQUIRED NO_MODULE)
# Data-parallel training (mpirun -np N clgraph train): on where an MPI is
# found (Debian: libopenmpi-dev); off, clgraph is one process as before.
set(MPI_CXX_SKIP_MPICXX ON)  # the C API only, no C++ bindings
find_package(MPI QUIET COMPONENTS CXX)
option(CLGRAPH_MPI "Data-parallel training over MPI (default: on where MPI is found)" ${MPI_CXX_FOUND})
if(CLGRAPH_MPI)
  find_package(MPI REQUIRED COMPONENTS CXX)
endif()

# Each kernel's parameters are declared once, in kernels/<family>.args
# (tools/kernel_args/declaration.h): clgraph_kernel_args writes from them
# the OpenCL parameter lists (CLG_PARAMS_<kernel>, embedded ahead of the
# family's source) and the host's argument structs
# (generated/kernel_args/<family>.h).
add_library(clgraph_kernel_decl STATIC tools/kernel_args/declaration.cpp)
target_include_directories(clgraph_kernel_decl PUBLIC ${CMAKE_SOURCE_DIR})
target_compile_options(clgraph_kernel_decl PRIVATE ${CLGRAPH_WARNINGS})
add_executable(clgraph_kernel_args tools/kernel_args/generate.cpp)
target_link_libraries(clgraph_kernel_args PRIVATE clgraph_kernel_decl)
target_compile_options(clgraph_kernel_args PRIVATE ${CLGRAPH_WARNINGS})
file(GLOB CLGRAPH_KERNEL_DECLARATIONS CONFIGURE_DEPENDS ${CMAKE_SOURCE_DIR}/kernels/*.args)
set(CLGRAPH_KERNEL_PARAMS_DIR ${CMAKE_BINARY_DIR}/generated/kernel_params)
set(CLGRAPH_KERNEL_PARAMS "")
set(CLGRAPH_KERNEL_ARG_HEADERS "")
foreach(decl ${CLGRAPH_KERNEL_DECLARATIONS})
  get_filename_component(family ${decl} NAME_WE)
  set(params ${CLGRAPH_KERNEL_PARAMS_DIR}/${family}.cl)
  set(header ${CMAKE_BINARY_DIR}/generated/kernel_args/${family}.h)
  add_custom_command(
    OUTPUT ${params} ${header}
    COMMAND ${CMAKE_COMMAND} -E make_directory ${CLGRAPH_KERNEL_PARAMS_DIR} ${CMAKE_BINARY_DIR}/generated/kernel_args
    COMMAND clgraph_kernel_args ${decl} ${family} ${params} ${header}
    DEPENDS clgraph_kernel_args ${decl}
    COMMENT "Generating the kernel arguments of kernels/${family}.cl"
    VERBATIM)
  list(APPEND CLGRAPH_KERNEL_PARAMS ${params})
  list(APPEND CLGRAPH_KERNEL_ARG_HEADERS ${header})
endforeach()

# OpenCL C sources are embedded into the binary so that it runs from any directory.
file(GLOB CLGRAPH_KERNEL_SOURCES CONFIGURE_DEPENDS ${CMAKE_SOURCE_DIR}/kernels/*.cl)
set(CLGRAPH_EMBEDDED ${CMAKE_BINARY_DIR}/generated/embedded_kernels.cpp)
string(REPLACE ";" "|" CLGRAPH_KERNEL_LIST "${CLGRAPH_KERNEL_SOURCES}")
add_custom_command(
  OUTPUT ${CLGRAPH_EMBEDDED}
  COMMAND ${CMAKE_COMMAND} -DOUT=${CLGRAPH_EMBEDDED} "-DSOURCES=${CLGRAPH_KERNEL_LIST}"
          -DPARAMS_DIR=${CLGRAPH_KERNEL_PARAMS_DIR} -P ${CMAKE_SOURCE_DIR}/cmake/embed_kernels.cmake
  DEPENDS ${CLGRAPH_KERNEL_SOURCES} ${CLGRAPH_KERNEL_PARAMS} ${CMAKE_SOURCE_DIR}/cmake/embed_kernels.cmake
  COMMENT "Embedding OpenCL kernels"
  VERBATIM)

file(GLOB CLGRAPH_RUNTIME_SOURCES CONFIGURE_DEPENDS runtime/*.cpp)
add_library(clgraph_runtime STATIC ${CLGRAPH_RUNTIME_SOURCES} ${CLGRAPH_EMBEDDED})
target_include_directories(clgraph_runtime PUBLIC ${CMAKE_SOURCE_DIR})
target_compile_definitions(clgraph_runtime PUBLIC CL_TARGET_OPENCL_VERSION=120)
target_link_libraries(clgraph_runtime PUBLIC OpenCL::OpenCL Threads::Threads)
target_compile_options(clgraph_runtime PRIVATE ${CLGRAPH_WARNINGS})

# Ops register themselves from static initialisers, so the graph library is an
# object library: a static archive would let the linker drop unreferenced ops.
file(GLOB CLGRAPH_GRAPH_SOURCES CONFIGURE_DEPENDS graph/*.cpp graph/ops/*.cpp)
add_library(clgraph_graph OBJECT ${CLGRAPH_GRAPH_SOURCES} ${CLGRAPH_KERNEL_ARG_HEADERS})
target_include_directories(clgraph_graph PUBLIC ${CMAKE_SOURCE_DIR} ${CMAKE_BINARY_DIR}/generated ${CLBLAST_INCLUDE_DIR})
target_link_libraries(clgraph_graph PUBLIC clgraph_runtime nlohmann_json::nlohmann_json ${CLBLAST_LIBRARY})
target_compile_options(clgraph_graph PRIVATE ${CLGRAPH_WARNINGS})

file(GLOB CLGRAPH_MODEL_SOURCES CONFIGURE_DEPENDS models/*.cpp)
add_library(clgraph_models STATIC ${CLGRAPH_MODEL_SOURCES})
target_link_libraries(clgraph_models PUBLIC clgraph_graph)
target_compile_options(clgraph_models PRIVATE ${CLGRAPH_WARNINGS})

file(GLOB CLGRAPH_TRAIN_SOURCES CONFIGURE_DEPENDS train/*.cpp)
add_library(clgraph_train STATIC ${CLGRAPH_TRAIN_SOURCES})
target_link_libraries(clgraph_train PUBLIC clgraph_models ${OpenCV_LIBS} Eigen3::Eigen)
target_include_directories(clgraph_train PUBLIC ${OpenCV_INCLUDE_DIRS})
target_compile_options(clgraph_train PRIVATE ${CLGRAPH_WARNINGS})
if(CLGRAPH_MPI)
  target_link_libraries(clgraph_train PUBLIC MPI::MPI_CXX)
  target_compile_definitions(clgraph_train PUBLIC CLGRAPH_HAVE_MPI=1)
endif()

file(GLOB CLGRAPH_BENCH_SOURCES CONFIGURE_DEPENDS bench/*.cpp)
file(GLOB CLGRAPH_APP_SOURCES CONFIGURE_DEPENDS app/*.cpp)
list(REMOVE_ITEM CLGRAPH_APP_SOURCES ${CMAKE_SOURCE_DIR}/app/main.cpp)
# The commands without main(): the fuzz targets and their regression test
# check configuration files against the same option tables.
add_library(clgraph_app OBJECT ${CLGRAPH_APP_SOURCES} ${CLGRAPH_BENCH_SOURCES})
target_link_libraries(clgraph_app PUBLIC clgraph_train)
target_compile_options(clgraph_app PRIVATE ${CLGRAPH_WARNINGS})
add_executable(clgraph app/main.cpp)
target_link_libraries(clgraph PRIVATE clgraph_app clgraph_train)
target_compile_options(clgraph PRIVATE ${CLGRAPH_WARNINGS})

enable_testing()
add_subdirectory(tests)
if(CLGRAPH_FUZZ)
  add_subdirectory(fuzz)
endif()
