# A program that embeds diffcalib through its installed CMake package:
#   cmake -S examples/embed -B build-embed -DCMAKE_PREFIX_PATH=<diffcalib's install prefix>
cmake_minimum_required(VERSION 3.20)
project(diffcalib_embed_example LANGUAGES CXX)
set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
find_package(diffcalib 0.1 REQUIRED)
add_executable(calibrate-images main.cpp)
target_link_libraries(calibrate-images PRIVATE diffcalib::engine)
