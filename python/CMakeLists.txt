# The Python package's native module (pyproject.toml builds it through
# scikit-build-core): the engine's targets, bound with nanobind, installed with the
# compile helper and the shipped model into the package's folder.
find_package(Python 3.9 REQUIRED COMPONENTS Interpreter Development.Module)
# nanobind comes from the build environment; ask it where it is on every configure
# (an isolated build's environment differs from one build to the next)
execute_process(COMMAND "${Python_EXECUTABLE}" -m nanobind --cmake_dir OUTPUT_STRIP_TRAILING_WHITESPACE
                OUTPUT_VARIABLE nanobind_ROOT RESULT_VARIABLE nanobind_found)
if(NOT nanobind_found EQUAL 0)
  message(FATAL_ERROR "The Python module needs nanobind (pip install nanobind) for ${Python_EXECUTABLE}")
endif()
unset(nanobind_DIR CACHE)
find_package(nanobind CONFIG REQUIRED)

nanobind_add_module(_diffcalib NB_STATIC module.cpp)
target_link_libraries(_diffcalib PRIVATE diffcalib_engine)
target_compile_definitions(_diffcalib PRIVATE DIFFCALIB_VERSION="${PROJECT_VERSION}")
add_dependencies(_diffcalib diffcalib-prewarm)

install(TARGETS _diffcalib LIBRARY DESTINATION diffcalib COMPONENT python)
# found beside the module (engine/prewarm/prewarmer.cpp looks beside the library)
install(TARGETS diffcalib-prewarm RUNTIME DESTINATION diffcalib COMPONENT python)
install(DIRECTORY ${PROJECT_SOURCE_DIR}/models/diffcalib-default DESTINATION diffcalib/models COMPONENT python)
