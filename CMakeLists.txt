cmake_minimum_required(VERSION 3.20)
project(diffcalib VERSION 0.1.0 LANGUAGES C CXX)

if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

option(DIFFCALIB_BUILD_TESTS "Build the GoogleTest suites" ON)
option(DIFFCALIB_SANITIZE "Build with AddressSanitizer and UndefinedBehaviorSanitizer" OFF)
option(DIFFCALIB_FUZZ "Build the libFuzzer targets in tests/fuzz (clang)" OFF)
option(DIFFCALIB_PYTHON "Build the Python package's module (python/; pip install . turns it on)" OFF)

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)

add_compile_options(-Wall -Wextra -Wpedantic -Wshadow -Wno-missing-field-initializers)
if(DIFFCALIB_SANITIZE)
  add_compile_options(-fsanitize=address,undefined -fno-omit-frame-pointer -fno-sanitize-recover=undefined)
  add_link_options(-fsanitize=address,undefined)
endif()

find_package(Vulkan REQUIRED)
find_package(Threads REQUIRED)
find_package(ZLIB REQUIRED)  # deflated zip entries (engine/io/zip.cpp)
find_program(GLSLANG_VALIDATOR glslangValidator REQUIRED)
# Debian 12's OpenImageIO CMake package references files it does not ship; pkg-config works.
find_package(PkgConfig REQUIRED)
pkg_check_modules(OIIO REQUIRED IMPORTED_TARGET OpenImageIO)
pkg_check_modules(HDF5 REQUIRED IMPORTED_TARGET hdf5)
find_package(Eigen3 REQUIRED NO_MODULE)

# position-independent, so that the C API's shared library (below) can take the
# engine and its shaders in
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
include(cmake/shaders.cmake)
diffcalib_embed_shaders(diffcalib_shaders ${CMAKE_CURRENT_SOURCE_DIR}/shaders)

file(GLOB ENGINE_SOURCES CONFIGURE_DEPENDS
  engine/*.cpp engine/util/*.cpp engine/vk/*.cpp engine/graph/*.cpp engine/ops/*.cpp
  engine/io/*.cpp engine/models/*.cpp engine/diffusion/*.cpp engine/prewarm/*.cpp calib/*.cpp)
add_library(diffcalib_engine STATIC ${ENGINE_SOURCES})
add_library(diffcalib::engine ALIAS diffcalib_engine)
if(DIFFCALIB_SANITIZE)  # an instrumented static library needs the sanitizer runtimes wherever it is linked
  target_link_options(diffcalib_engine INTERFACE -fsanitize=address,undefined)
endif()
include(GNUInstallDirs)
target_include_directories(diffcalib_engine PUBLIC $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}>
                                                  $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}/diffcalib>)
# where an installed library looks for the shipped model (calib::default_model_folder)
set_source_files_properties(calib/calibrator.cpp PROPERTIES COMPILE_DEFINITIONS
  DIFFCALIB_INSTALLED_MODEL="${CMAKE_INSTALL_FULL_DATADIR}/diffcalib/models/diffcalib-default")
set_source_files_properties(calib/c_api.cpp PROPERTIES COMPILE_DEFINITIONS DIFFCALIB_VERSION="${PROJECT_VERSION}")
target_link_libraries(diffcalib_engine PUBLIC Vulkan::Vulkan Threads::Threads PRIVATE diffcalib_shaders PkgConfig::OIIO Eigen3::Eigen ZLIB::ZLIB)

# `diffcalib eval`'s datasets (HDF5 among them), metrics and report: only the
# command line links it, so the engine and its CMake package need no HDF5.
file(GLOB EVAL_SOURCES CONFIGURE_DEPENDS eval/*.cpp)
add_library(diffcalib_eval STATIC ${EVAL_SOURCES})
target_link_libraries(diffcalib_eval PUBLIC diffcalib_engine PRIVATE PkgConfig::HDF5 Eigen3::Eigen)

# The compile process of prewarm::Prewarmer (engine/prewarm/prewarmer.h), found where prewarmer.cpp
# says: beside the executable or library, in libexec/diffcalib, or in this build tree.
add_executable(diffcalib-prewarm apps/prewarm.cpp)
target_link_libraries(diffcalib-prewarm PRIVATE diffcalib_engine)
target_link_options(diffcalib-prewarm PRIVATE -Wl,--as-needed)
install(TARGETS diffcalib-prewarm RUNTIME DESTINATION ${CMAKE_INSTALL_LIBEXECDIR}/diffcalib)
set_source_files_properties(engine/prewarm/prewarmer.cpp PROPERTIES COMPILE_DEFINITIONS
  "DIFFCALIB_PREWARM_INSTALLED=\"${CMAKE_INSTALL_FULL_LIBEXECDIR}/diffcalib/diffcalib-prewarm\";DIFFCALIB_PREWARM_BUILT=\"${CMAKE_BINARY_DIR}/diffcalib-prewarm\"")

find_package(BLAS)
add_executable(diffcalib apps/diffcalib.cpp apps/run_app.cpp apps/bench.cpp apps/info.cpp apps/device_check.cpp apps/calibrate.cpp apps/eval.cpp apps/model.cpp
  apps/summary.cpp)
target_link_libraries(diffcalib PRIVATE diffcalib_engine diffcalib_eval Eigen3::Eigen)
target_compile_definitions(diffcalib PRIVATE DIFFCALIB_VERSION="${PROJECT_VERSION}")
add_dependencies(diffcalib diffcalib-prewarm)
if(BLAS_FOUND)
  target_link_libraries(diffcalib PRIVATE ${BLAS_LIBRARIES})
  target_compile_definitions(diffcalib PRIVATE DIFFCALIB_HAVE_BLAS=1)
endif()
install(TARGETS diffcalib RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
# info + bench only, without OpenImageIO / HDF5 / BLAS at run time (--as-needed drops
# the libraries it never calls), to carry to a machine with nothing but a Vulkan driver.
add_executable(diffcalib-devcheck apps/devcheck.cpp apps/run_app.cpp apps/bench.cpp apps/info.cpp apps/device_check.cpp)
target_link_libraries(diffcalib-devcheck PRIVATE diffcalib_engine Eigen3::Eigen)
target_link_options(diffcalib-devcheck PRIVATE -Wl,--as-needed)

# Procedural scenes with exact cameras (training and evaluation data).
add_library(diffcalib_synth STATIC synth/scene.cpp)
target_include_directories(diffcalib_synth PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
add_executable(diffcalib-synth synth/main.cpp)
target_link_libraries(diffcalib-synth PRIVATE diffcalib_synth diffcalib_engine)
install(TARGETS diffcalib-synth RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
# The shipped model, where `diffcalib calibrate` finds it without --model.
install(DIRECTORY models/diffcalib-default DESTINATION ${CMAKE_INSTALL_DATADIR}/diffcalib/models OPTIONAL)

# The library for embedding (docs/embedding.md): find_package(diffcalib) gives
# diffcalib::engine, headers under include/diffcalib/ as they sit in the tree.
# The C API (calib/c_api.h) as libdiffcalib.so for C and FFI users: only the
# diffcalib_* functions are exported.
add_library(diffcalib_c SHARED calib/c_api.cpp)
target_link_libraries(diffcalib_c PRIVATE diffcalib_engine)
add_dependencies(diffcalib_c diffcalib-prewarm)
target_link_options(diffcalib_c PRIVATE -Wl,--version-script=${CMAKE_CURRENT_SOURCE_DIR}/cmake/c_api.map)
set_target_properties(diffcalib_c PROPERTIES OUTPUT_NAME diffcalib VERSION ${PROJECT_VERSION}
                      SOVERSION ${PROJECT_VERSION_MAJOR}.${PROJECT_VERSION_MINOR} EXPORT_NAME c
                      LINK_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/cmake/c_api.map)
target_include_directories(diffcalib_c INTERFACE $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}>
                                                 $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}/diffcalib>)
set_target_properties(diffcalib_engine PROPERTIES EXPORT_NAME engine)
set_target_properties(diffcalib_shaders PROPERTIES EXPORT_NAME shaders)
install(TARGETS diffcalib_engine diffcalib_shaders diffcalib_c EXPORT diffcalibTargets
        ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR} LIBRARY DESTINATION ${CMAKE_INSTALL_LIBDIR})
install(DIRECTORY engine calib DESTINATION ${CMAKE_INSTALL_INCLUDEDIR}/diffcalib FILES_MATCHING PATTERN "*.h")
install(EXPORT diffcalibTargets NAMESPACE diffcalib:: DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/diffcalib)
include(CMakePackageConfigHelpers)
write_basic_package_version_file(${CMAKE_CURRENT_BINARY_DIR}/diffcalibConfigVersion.cmake
                                 COMPATIBILITY SameMinorVersion)
install(FILES cmake/diffcalibConfig.cmake ${CMAKE_CURRENT_BINARY_DIR}/diffcalibConfigVersion.cmake
        DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/diffcalib)

# The Blender add-on as Blender installs add-ons: a zip holding one module folder
# (the package's diffcalib.blender, which imports the package only when it runs)
set(addon_dir ${CMAKE_BINARY_DIR}/blender-addon)
file(MAKE_DIRECTORY ${addon_dir})
add_custom_command(OUTPUT ${CMAKE_BINARY_DIR}/diffcalib-blender-addon.zip
                   COMMAND ${CMAKE_COMMAND} -E make_directory ${addon_dir}/diffcalib_camera
                   COMMAND ${CMAKE_COMMAND} -E copy ${CMAKE_SOURCE_DIR}/python/diffcalib/blender/__init__.py
                           ${addon_dir}/diffcalib_camera/__init__.py
                   COMMAND ${CMAKE_COMMAND} -E tar cf ${CMAKE_BINARY_DIR}/diffcalib-blender-addon.zip --format=zip
                           diffcalib_camera
                   WORKING_DIRECTORY ${addon_dir} DEPENDS ${CMAKE_SOURCE_DIR}/python/diffcalib/blender/__init__.py
                   COMMENT "Blender add-on zip")
add_custom_target(blender_addon ALL DEPENDS ${CMAKE_BINARY_DIR}/diffcalib-blender-addon.zip)
if(DIFFCALIB_PYTHON)
  add_subdirectory(python)
endif()
if(DIFFCALIB_BUILD_TESTS)
  enable_testing()
  add_subdirectory(tests)
endif()
if(DIFFCALIB_FUZZ)
  add_subdirectory(tests/fuzz)
endif()
