# find_package(diffcalib): the engine library as diffcalib::engine (docs/embedding.md).
# It is static, so its private dependencies are found here too, the same way the
# project's own build finds them (Debian 12 packages).
include(CMakeFindDependencyMacro)
find_dependency(Vulkan)
find_dependency(Threads)
find_dependency(ZLIB)
find_dependency(Eigen3 NO_MODULE)
find_dependency(PkgConfig)
if(NOT TARGET PkgConfig::OIIO)
  pkg_check_modules(OIIO REQUIRED IMPORTED_TARGET OpenImageIO)
endif()
include(${CMAKE_CURRENT_LIST_DIR}/diffcalibTargets.cmake)
