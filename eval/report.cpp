#include "eval/report.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <sstream>

#include "engine/util/stats.h"

namespace diffcalib::eval {

using nlohmann::json;
using util::median_of;

namespace {

std::string svg_scatter(const DatasetResult& d) {
  // estimated vs true fx (4-DoF and 1-DoF), both axes in pixels of the input image
  double lo = 1e300, hi = 0;
  for (const auto& s : d.samples) {
    lo = std::min(lo, s.truth.fx), hi = std::max(hi, s.truth.fx);
    for (const char* n : {"4dof", "1dof"})
      if (s.solvers.count(n)) lo = std::min(lo, s.solvers.at(n).k.fx), hi = std::max(hi, s.solvers.at(n).k.fx);
  }
  lo *= 0.9, hi *= 1.1;
  const double size = 320, pad = 40;
  auto px = [&](double v) { return pad + (v - lo) / (hi - lo) * size; };
  auto py = [&](double v) { return pad + size - (v - lo) / (hi - lo) * size; };
  std::ostringstream s;
  s << "<svg xmlns='http://www.w3.org/2000/svg' width='" << size + 2 * pad << "' height='" << size + 2 * pad << "'>";
  s << "<rect x='" << pad << "' y='" << pad << "' width='" << size << "' height='" << size << "' fill='none' stroke='#888'/>";
  s << "<line x1='" << px(lo) << "' y1='" << py(lo) << "' x2='" << px(hi) << "' y2='" << py(hi) << "' stroke='#bbb' stroke-dasharray='4'/>";
  const std::pair<const char*, const char*> series[] = {{"1dof", "#e08020"}, {"4dof", "#2060c0"}};
  for (const auto& [n, colour] : series)
    for (const auto& smp : d.samples)
      if (smp.solvers.count(n))
        s << "<circle cx='" << px(smp.truth.fx) << "' cy='" << py(smp.solvers.at(n).k.fx) << "' r='2.5' fill='" << colour
          << "' fill-opacity='0.7'><title>" << smp.name << ": true " << smp.truth.fx << ", " << n << " "
          << smp.solvers.at(n).k.fx << "</title></circle>";
  s << "<text x='" << pad + size / 2 << "' y='" << size + 2 * pad - 8 << "' text-anchor='middle' font-size='12'>true fx (px)</text>";
  s << "<text x='12' y='" << pad + size / 2 << "' font-size='12' transform='rotate(-90 12 " << pad + size / 2
    << ")' text-anchor='middle'>estimated fx (px)</text>";
  char buf[64];
  std::snprintf(buf, sizeof(buf), "%.0f", lo);
  s << "<text x='" << pad << "' y='" << pad + size + 14 << "' font-size='10'>" << buf << "</text>";
  std::snprintf(buf, sizeof(buf), "%.0f", hi);
  s << "<text x='" << pad + size << "' y='" << pad + size + 14 << "' font-size='10' text-anchor='end'>" << buf << "</text>";
  s << "<text x='" << pad + 6 << "' y='" << pad + 14 << "' font-size='11' fill='#2060c0'>4-DoF</text>";
  s << "<text x='" << pad + 6 << "' y='" << pad + 28 << "' font-size='11' fill='#e08020'>1-DoF</text>";
  s << "</svg>";
  return s.str();
}

std::string svg_cdf(const DatasetResult& d, bool focal) {
  // cumulative distribution of the error, per solver, on [0, xmax]
  const double w = 360, h = 240, pad = 40;
  double xmax = 0;
  for (const auto& n : d.solver_names()) xmax = std::max(xmax, median_of(d.errors(n, focal)) * 3);
  xmax = std::max(xmax, 0.05);
  std::ostringstream s;
  s << "<svg xmlns='http://www.w3.org/2000/svg' width='" << w + 2 * pad << "' height='" << h + 2 * pad << "'>";
  s << "<rect x='" << pad << "' y='" << pad << "' width='" << w << "' height='" << h << "' fill='none' stroke='#888'/>";
  const std::map<std::string, std::string> colours{{"4dof", "#2060c0"}, {"1dof", "#e08020"}, {"baseline", "#909090"}};
  int row = 0;
  for (const auto& n : d.solver_names()) {
    std::vector<double> e = d.errors(n, focal);
    std::sort(e.begin(), e.end());
    s << "<polyline fill='none' stroke='" << colours.at(n) << "' stroke-width='1.5' points='" << pad << "," << pad + h;
    for (size_t i = 0; i < e.size(); ++i) {
      const double x = pad + std::min(e[i], xmax) / xmax * w;
      s << " " << x << "," << pad + h - static_cast<double>(i) / e.size() * h << " " << x << ","
        << pad + h - static_cast<double>(i + 1) / e.size() * h;
    }
    s << "'/>";
    s << "<text x='" << pad + w - 6 << "' y='" << pad + h - 10 - 14 * row++ << "' font-size='11' text-anchor='end' fill='"
      << colours.at(n) << "'>" << n << "</text>";
  }
  char buf[64];
  std::snprintf(buf, sizeof(buf), "%.3f", xmax);
  s << "<text x='" << pad << "' y='" << pad + h + 14 << "' font-size='10'>0</text>";
  s << "<text x='" << pad + w << "' y='" << pad + h + 14 << "' font-size='10' text-anchor='end'>" << buf << "</text>";
  s << "<text x='" << pad + w / 2 << "' y='" << pad + h + 30 << "' font-size='12' text-anchor='middle'>"
    << (focal ? "e_f" : "e_b") << "</text>";
  s << "<text x='" << pad - 6 << "' y='" << pad + 4 << "' font-size='10' text-anchor='end'>1</text>";
  s << "<text x='" << pad - 6 << "' y='" << pad + h << "' font-size='10' text-anchor='end'>0</text>";
  s << "</svg>";
  return s.str();
}

std::string html_escape(const std::string& in) {
  std::string out;
  for (char c : in) {
    if (c == '<') out += "&lt;";
    else if (c == '>') out += "&gt;";
    else if (c == '&') out += "&amp;";
    else if (c == '\'') out += "&#39;";
    else if (c == '"') out += "&quot;";
    else out += c;
  }
  return out;
}

}  // namespace

std::string html_report(const json& settings, const std::vector<DatasetResult>& results) {
  std::ostringstream h;
  h << "<!DOCTYPE html><html><head><meta charset='utf-8'><title>diffcalib eval</title><style>"
       "body{font-family:sans-serif;margin:2em;max-width:1100px}table{border-collapse:collapse;margin:1em 0}"
       "td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}th{background:#f4f4f4}"
       ".plots{display:flex;flex-wrap:wrap;gap:1em}details{margin:1em 0}</style></head><body>";
  h << "<h1>diffcalib eval</h1><p>" << html_escape(settings.dump()) << "</p>";
  char buf[256];
  for (const auto& d : results) {
    const json m = d.summary();
    h << "<h2>" << html_escape(d.name) << " (" << d.samples.size() << " images)</h2>";
    h << "<table><tr><th>solver</th><th>e_f mean</th><th>e_f median</th><th>e_b mean</th><th>e_b median</th></tr>";
    for (const auto& n : d.solver_names()) {
      std::snprintf(buf, sizeof(buf), "<tr><td>%s</td><td>%.4f</td><td>%.4f</td><td>%.4f</td><td>%.4f</td></tr>", n.c_str(),
                    m[n]["e_f_mean"].get<double>(), m[n]["e_f_median"].get<double>(), m[n]["e_b_mean"].get<double>(),
                    m[n]["e_b_median"].get<double>());
      h << buf;
    }
    h << "</table>";
    if (m.contains("by_aspect")) {
      h << "<table><tr><th>W/H</th><th>images</th>";
      for (const auto& n : d.solver_names()) h << "<th>" << n << " e_f mean</th><th>" << n << " e_b mean</th>";
      h << "</tr>";
      for (const auto& [aspect, g] : m["by_aspect"].items()) {
        h << "<tr><td>" << aspect << "</td><td>" << g["images"].get<int>() << "</td>";
        for (const auto& n : d.solver_names()) {
          std::snprintf(buf, sizeof(buf), "<td>%.4f</td><td>%.4f</td>", g[n]["e_f_mean"].get<double>(),
                        g[n]["e_b_mean"].get<double>());
          h << buf;
        }
        h << "</tr>";
      }
      h << "</table>";
    }
    if (m.contains("reconstruction")) {
      const json& r = m["reconstruction"];
      std::snprintf(buf, sizeof(buf),
                    "<p>Reconstruction (%d images): Chamfer L1 mean %.4f, median %.4f; F-score mean %.4f, median %.4f</p>",
                    r["images"].get<int>(), r["chamfer_l1_mean"].get<double>(), r["chamfer_l1_median"].get<double>(),
                    r["f_score_mean"].get<double>(), r["f_score_median"].get<double>());
      h << buf;
    }
    h << "<div class='plots'><div><h3>estimated vs true focal</h3>" << svg_scatter(d) << "</div><div><h3>e_f distribution</h3>"
      << svg_cdf(d, true) << "</div><div><h3>e_b distribution</h3>" << svg_cdf(d, false) << "</div></div>";
    h << "<details><summary>per image</summary><table><tr><th>image</th><th>true fx</th><th>true fy</th>";
    for (const auto& n : d.solver_names()) h << "<th>" << n << " fx</th><th>" << n << " e_f</th><th>" << n << " e_b</th>";
    h << "</tr>";
    for (const auto& s : d.samples) {
      std::snprintf(buf, sizeof(buf), "<td>%.1f</td><td>%.1f</td>", s.truth.fx, s.truth.fy);
      h << "<tr><td>" << html_escape(s.name) << "</td>" << buf;
      for (const auto& n : d.solver_names()) {
        const SolverScore& sc = s.solvers.at(n);
        std::snprintf(buf, sizeof(buf), "<td>%.1f</td><td>%.4f</td><td>%.4f</td>", sc.k.fx, sc.e_f, sc.e_b);
        h << buf;
      }
      h << "</tr>";
    }
    h << "</table></details>";
  }
  h << "</body></html>\n";
  return h.str();
}

void print_table(const std::vector<DatasetResult>& results) {
  std::printf("%-20s %7s %-9s %9s %9s %9s %9s\n", "dataset", "images", "solver", "e_f mean", "e_f med", "e_b mean", "e_b med");
  for (const auto& d : results) {
    const json m = d.summary();
    for (const auto& n : d.solver_names())
      std::printf("%-20s %7zu %-9s %9.4f %9.4f %9.4f %9.4f\n", d.name.substr(0, 20).c_str(), d.samples.size(), n.c_str(),
                  m[n]["e_f_mean"].get<double>(), m[n]["e_f_median"].get<double>(), m[n]["e_b_mean"].get<double>(),
                  m[n]["e_b_median"].get<double>());
    if (m.contains("reconstruction")) {
      const json& r = m["reconstruction"];
      std::printf("%-20s %7d %-9s chamfer L1 mean %.4f median %.4f, F-score mean %.4f median %.4f\n",
                  d.name.substr(0, 20).c_str(), r["images"].get<int>(), "points", r["chamfer_l1_mean"].get<double>(),
                  r["chamfer_l1_median"].get<double>(), r["f_score_mean"].get<double>(), r["f_score_median"].get<double>());
    }
  }
}

}  // namespace diffcalib::eval
