// diffcalib-prewarm: the compile process that prewarm::Prewarmer starts on lavapipe
// (engine/prewarm/prewarmer.h); it talks to the library through its stdin and stdout and is
// not meant to be run by hand.
#include "engine/prewarm/prewarmer.h"

int main(int argc, char** argv) { return diffcalib::prewarm::serve_compiles(argc, argv); }
