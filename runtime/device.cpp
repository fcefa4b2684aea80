#include "runtime/device.h"

#include <algorithm>
#include <cctype>
#include <cstdlib>
#include <sstream>

#include "runtime/cl_error.h"
#include "runtime/settings.h"

namespace clg {
namespace {

std::string device_string(cl_device_id d, cl_device_info what) {
  size_t n = 0;
  CLG_CHECK(clGetDeviceInfo(d, what, 0, nullptr, &n), "querying device");
  std::string s(n, '\0');
  CLG_CHECK(clGetDeviceInfo(d, what, n, s.data(), nullptr), "querying device");
  while (!s.empty() && (s.back() == '\0' || s.back() == ' ')) s.pop_back();
  return s;
}

template <typename T>
T device_value(cl_device_id d, cl_device_info what) {
  T v{};
  CLG_CHECK(clGetDeviceInfo(d, what, sizeof(T), &v, nullptr), "querying device");
  return v;
}

std::string lower(std::string s) {
  std::transform(s.begin(), s.end(), s.begin(), [](unsigned char c) { return static_cast<char>(std::tolower(c)); });
  return s;
}

}  // namespace

std::vector<DeviceInfo> list_devices() {
  cl_uint nplat = 0;
  cl_int err = clGetPlatformIDs(0, nullptr, &nplat);
  if (err == -1001 || nplat == 0) return {};
  CLG_CHECK(err, "listing OpenCL platforms");
  std::vector<cl_platform_id> plats(nplat);
  CLG_CHECK(clGetPlatformIDs(nplat, plats.data(), nullptr), "listing OpenCL platforms");
  std::vector<DeviceInfo> out;
  for (cl_platform_id p : plats) {
    size_t n = 0;
    clGetPlatformInfo(p, CL_PLATFORM_NAME, 0, nullptr, &n);
    std::string pname(n, '\0');
    clGetPlatformInfo(p, CL_PLATFORM_NAME, n, pname.data(), nullptr);
    while (!pname.empty() && pname.back() == '\0') pname.pop_back();
    cl_uint ndev = 0;
    if (clGetDeviceIDs(p, CL_DEVICE_TYPE_ALL, 0, nullptr, &ndev) != CL_SUCCESS || ndev == 0) continue;
    std::vector<cl_device_id> devs(ndev);
    CLG_CHECK(clGetDeviceIDs(p, CL_DEVICE_TYPE_ALL, ndev, devs.data(), nullptr), "listing devices of " + pname);
    for (cl_device_id d : devs) {
      DeviceInfo info;
      info.platform = p;
      info.id = d;
      info.index = static_cast<int>(out.size());
      info.platform_name = pname;
      info.name = device_string(d, CL_DEVICE_NAME);
      info.vendor = device_string(d, CL_DEVICE_VENDOR);
      info.driver_version = device_string(d, CL_DRIVER_VERSION);
      info.device_version = device_string(d, CL_DEVICE_VERSION);
      auto type = device_value<cl_device_type>(d, CL_DEVICE_TYPE);
      info.is_gpu = (type & CL_DEVICE_TYPE_GPU) != 0;
      info.is_cpu = (type & CL_DEVICE_TYPE_CPU) != 0;
      info.has_fp64 = device_value<cl_ulong>(d, CL_DEVICE_DOUBLE_FP_CONFIG) != 0;
      info.compute_units = device_value<cl_uint>(d, CL_DEVICE_MAX_COMPUTE_UNITS);
      info.clock_mhz = device_value<cl_uint>(d, CL_DEVICE_MAX_CLOCK_FREQUENCY);
      info.max_work_group_size = device_value<size_t>(d, CL_DEVICE_MAX_WORK_GROUP_SIZE);
      auto dims = device_value<cl_uint>(d, CL_DEVICE_MAX_WORK_ITEM_DIMENSIONS);
      info.max_work_item_sizes.resize(dims);
      CLG_CHECK(clGetDeviceInfo(d, CL_DEVICE_MAX_WORK_ITEM_SIZES, sizeof(size_t) * dims, info.max_work_item_sizes.data(),
                                nullptr),
                "querying device");
      info.global_mem_bytes = device_value<cl_ulong>(d, CL_DEVICE_GLOBAL_MEM_SIZE);
      info.local_mem_bytes = device_value<cl_ulong>(d, CL_DEVICE_LOCAL_MEM_SIZE);
      info.max_alloc_bytes = device_value<cl_ulong>(d, CL_DEVICE_MAX_MEM_ALLOC_SIZE);
      info.mem_base_addr_align_bytes = device_value<cl_uint>(d, CL_DEVICE_MEM_BASE_ADDR_ALIGN) / 8;
      info.preferred_vector_width_float = device_value<cl_uint>(d, CL_DEVICE_PREFERRED_VECTOR_WIDTH_FLOAT);
      out.push_back(std::move(info));
    }
  }
  return out;
}

DeviceInfo select_device(const std::string& selector_in) {
  std::string selector = selector_in;
  std::string source = "--device";
  if (selector.empty()) {
    if (std::string from_settings = settings().device; !from_settings.empty()) {
      selector = from_settings;
      source = "CLGRAPH_DEVICE";
    }
  }
  auto devices = list_devices();
  if (devices.empty())
    throw Error("no OpenCL device found: install an OpenCL driver (scripts/setup.sh installs pocl-opencl-icd)");
  auto describe = [&] {
    std::ostringstream os;
    for (const auto& d : devices) os << "\n  [" << d.index << "] " << d.name << " (" << d.platform_name << ")";
    return os.str();
  };
  if (selector.empty()) {
    for (const auto& d : devices)
      if (d.is_gpu) return d;
    return devices.front();
  }
  bool numeric = std::all_of(selector.begin(), selector.end(), [](unsigned char c) { return std::isdigit(c); });
  if (numeric) {
    size_t idx = std::stoul(selector);
    if (idx < devices.size()) return devices[idx];
    throw Error(source + " '" + selector + "': there is no device with that index; the devices are:" + describe());
  }
  std::string needle = lower(selector);
  for (const auto& d : devices)
    if (lower(d.name).find(needle) != std::string::npos || lower(d.platform_name).find(needle) != std::string::npos)
      return d;
  throw Error(source + " '" + selector + "' matches no device name or platform; the devices are:" + describe());
}

bool DeviceInfo::is_pocl() const { return platform_name.find("Portable Computing Language") != std::string::npos; }

bool DeviceInfo::pocl_kernel_cache() const {
  const char* env = std::getenv("POCL_KERNEL_CACHE");
  return is_pocl() && !(env && std::string(env) == "0");
}

}  // namespace clg
