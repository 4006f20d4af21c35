// `diffcalib info --check`: the models' kernel families on a device against their CPU references.
#pragma once
#include "engine/runtime.h"

namespace diffcalib::app {
// Runs every check on rt's device in fp32 and fp16, prints one line each and a
// summary; returns how many differ from the reference beyond their tolerance.
int check_device(Runtime& rt);
}  // namespace diffcalib::app
