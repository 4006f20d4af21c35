// The matrix units a device offers through VK_KHR_cooperative_matrix (tensor cores
// on NVIDIA, WMMA on AMD RDNA3, XMX on Intel Arc; emulated by lavapipe from Mesa
// 26): the shapes of one multiply-add on them. Defined here because the Vulkan
// headers of Debian 12 (1.3.239) predate the extension.
#pragma once
#include <vulkan/vulkan.h>

#include <cstdint>
#include <string>
#include <vector>

namespace diffcalib::vk {

inline constexpr const char* kCooperativeMatrixExtension = "VK_KHR_cooperative_matrix";

// VkComponentTypeKHR's values
enum class MatrixComponent : uint32_t {
  f16 = 0, f32 = 1, f64 = 2, s8 = 3, s16 = 4, s32 = 5, s64 = 6, u8 = 7, u16 = 8, u32 = 9, u64 = 10,
  bf16 = 1000141000,
};
// VkScopeKHR's values
enum class MatrixScope : uint32_t { device = 1, workgroup = 2, subgroup = 3, queue_family = 5 };

// Result (M x N) = A (M x K) * B (K x N) + C (M x N), one cooperative operation.
struct MatrixShape {
  uint32_t m = 0, n = 0, k = 0;
  MatrixComponent a = MatrixComponent::f16, b = MatrixComponent::f16, c = MatrixComponent::f32,
                  result = MatrixComponent::f32;
  bool saturating = false;
  MatrixScope scope = MatrixScope::subgroup;
};

const char* component_name(MatrixComponent c);  // "f16", "f32", ... ("?" for others)
// "16x16x16 f16*f16+f32->f32 subgroup"
std::string describe(const MatrixShape& s);

// The shapes `pd` offers, or none where it lacks the extension (or the instance
// lacks the query).
std::vector<MatrixShape> matrix_shapes(VkInstance instance, VkPhysicalDevice pd);

// The shape the cooperative-matrix kernels use among `shapes`: fp16 A and B with
// fp32 C and result, subgroup scope, each side 8, 16 or 32; the largest product
// (16x16x16 where offered). Null where none qualifies.
const MatrixShape* kernel_matrix_shape(const std::vector<MatrixShape>& shapes);

// VkPhysicalDeviceCooperativeMatrixFeaturesKHR, to chain into vkCreateDevice.
struct CooperativeMatrixFeatures {
  VkStructureType type = static_cast<VkStructureType>(1000506000);
  void* next = nullptr;
  VkBool32 cooperative_matrix = VK_FALSE;
  VkBool32 robust_buffer_access = VK_FALSE;
};

}  // namespace diffcalib::vk
