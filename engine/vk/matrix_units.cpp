#include "engine/vk/matrix_units.h"

#include <cstring>

namespace diffcalib::vk {

namespace {

// VkCooperativeMatrixPropertiesKHR, laid out as the extension defines it
struct CooperativeMatrixProperties {
  VkStructureType type;
  void* next;
  uint32_t m, n, k;
  uint32_t a, b, c, result;
  VkBool32 saturating;
  uint32_t scope;
};
constexpr auto kPropertiesType = static_cast<VkStructureType>(1000506001);
using QueryFn = VkResult(VKAPI_PTR*)(VkPhysicalDevice, uint32_t*, CooperativeMatrixProperties*);

bool has_extension(VkPhysicalDevice pd, const char* name) {
  uint32_t n = 0;
  if (vkEnumerateDeviceExtensionProperties(pd, nullptr, &n, nullptr) != VK_SUCCESS) return false;
  std::vector<VkExtensionProperties> ext(n);
  if (vkEnumerateDeviceExtensionProperties(pd, nullptr, &n, ext.data()) < 0) return false;
  for (const auto& e : ext)
    if (std::strcmp(e.extensionName, name) == 0) return true;
  return false;
}

}  // namespace

const char* component_name(MatrixComponent c) {
  switch (c) {
    case MatrixComponent::f16: return "f16";
    case MatrixComponent::f32: return "f32";
    case MatrixComponent::f64: return "f64";
    case MatrixComponent::s8: return "s8";
    case MatrixComponent::s16: return "s16";
    case MatrixComponent::s32: return "s32";
    case MatrixComponent::s64: return "s64";
    case MatrixComponent::u8: return "u8";
    case MatrixComponent::u16: return "u16";
    case MatrixComponent::u32: return "u32";
    case MatrixComponent::u64: return "u64";
    case MatrixComponent::bf16: return "bf16";
  }
  return "?";
}

std::string describe(const MatrixShape& s) {
  const char* scope = s.scope == MatrixScope::subgroup    ? "subgroup"
                      : s.scope == MatrixScope::workgroup ? "workgroup"
                      : s.scope == MatrixScope::device    ? "device"
                                                          : "queue family";
  return std::to_string(s.m) + "x" + std::to_string(s.n) + "x" + std::to_string(s.k) + " " + component_name(s.a) +
         "*" + component_name(s.b) + "+" + component_name(s.c) + "->" + component_name(s.result) + " " + scope +
         (s.saturating ? " saturating" : "");
}

std::vector<MatrixShape> matrix_shapes(VkInstance instance, VkPhysicalDevice pd) {
  if (!has_extension(pd, kCooperativeMatrixExtension)) return {};
  auto query = reinterpret_cast<QueryFn>(
      vkGetInstanceProcAddr(instance, "vkGetPhysicalDeviceCooperativeMatrixPropertiesKHR"));
  if (!query) return {};
  uint32_t n = 0;
  if (query(pd, &n, nullptr) != VK_SUCCESS || n == 0) return {};
  std::vector<CooperativeMatrixProperties> raw(n, CooperativeMatrixProperties{kPropertiesType, nullptr, 0, 0, 0, 0, 0, 0, 0, 0, 0});
  if (query(pd, &n, raw.data()) < 0) return {};
  std::vector<MatrixShape> out;
  for (uint32_t i = 0; i < n; ++i) {
    const auto& p = raw[i];
    out.push_back({p.m, p.n, p.k, static_cast<MatrixComponent>(p.a), static_cast<MatrixComponent>(p.b),
                   static_cast<MatrixComponent>(p.c), static_cast<MatrixComponent>(p.result), p.saturating != 0,
                   static_cast<MatrixScope>(p.scope)});
  }
  return out;
}

const MatrixShape* kernel_matrix_shape(const std::vector<MatrixShape>& shapes) {
  auto side = [](uint32_t v) { return v == 8 || v == 16 || v == 32; };
  const MatrixShape* best = nullptr;
  for (const MatrixShape& s : shapes) {
    if (s.a != MatrixComponent::f16 || s.b != MatrixComponent::f16 || s.c != MatrixComponent::f32 ||
        s.result != MatrixComponent::f32 || s.scope != MatrixScope::subgroup || s.saturating)
      continue;
    if (!side(s.m) || !side(s.n) || !side(s.k)) continue;
    const auto volume = [](const MatrixShape& x) { return uint64_t{x.m} * x.n * x.k; };
    // the largest, and among equals the squarest (16x16x16 before 32x8x16)
    if (!best || volume(s) > volume(*best) || (volume(s) == volume(*best) && s.m == s.n && best->m != best->n))
      best = &s;
  }
  return best;
}

}  // namespace diffcalib::vk
