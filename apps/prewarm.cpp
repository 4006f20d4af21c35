// diffcalib-prewarm: the compile process that vk::Prewarmer starts on lavapipe
// (engine/vk/prewarm.h); it talks to the library through its stdin and stdout and is
// not meant to be run by hand.
#include "engine/vk/prewarm.h"

int main(int argc, char** argv) { return diffcalib::vk::serve_compiles(argc, argv); }
