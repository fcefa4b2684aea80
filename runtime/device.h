#pragma once
// Platform and device discovery, and the choice of a device from a selector.
#include <CL/cl.h>

#include <cstdint>
#include <string>
#include <vector>

namespace clg {

struct DeviceInfo {
  cl_platform_id platform = nullptr;
  cl_device_id id = nullptr;
  int index = 0;  // position in the flat list over all platforms
  std::string name;
  std::string vendor;
  std::string platform_name;
  std::string driver_version;
  std::string device_version;
  bool is_gpu = false;
  bool is_cpu = false;
  bool has_fp64 = false;
  cl_uint compute_units = 0;
  cl_uint clock_mhz = 0;
  size_t max_work_group_size = 0;
  std::vector<size_t> max_work_item_sizes;
  uint64_t global_mem_bytes = 0;
  uint64_t local_mem_bytes = 0;
  uint64_t max_alloc_bytes = 0;
  cl_uint mem_base_addr_align_bytes = 0;
  cl_uint preferred_vector_width_float = 0;

  std::string type_name() const { return is_gpu ? "GPU" : is_cpu ? "CPU" : "accelerator"; }
  // PoCL, and PoCL keeping compiled kernels in its own cache between
  // processes (unless $POCL_KERNEL_CACHE=0): the cold start depends on both.
  bool is_pocl() const;
  bool pocl_kernel_cache() const;
};

// Every device of every platform, in a stable order.
std::vector<DeviceInfo> list_devices();

// Chooses a device. The selector is an index into list_devices() or a
// case-insensitive substring of the device or platform name. An empty selector
// falls back to $CLGRAPH_DEVICE and then to the first GPU, else the first
// device. An unmatched selector throws clg::Error listing the devices.
DeviceInfo select_device(const std::string& selector = "");

}  // namespace clg
