// The outputs of `diffcalib eval` for people: an HTML report with inline SVG plots
// (estimated vs true focal, e_f and e_b distributions) and a table on stdout.
#pragma once
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "eval/scoring.h"

namespace diffcalib::eval {

std::string html_report(const nlohmann::json& settings, const std::vector<DatasetResult>& results);
void print_table(const std::vector<DatasetResult>& results);

}  // namespace diffcalib::eval
