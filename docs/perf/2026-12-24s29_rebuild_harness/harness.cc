// Times Rebuild<float> of a rebuild.cc (-DREBUILD_SRC) on a state from dump.py; writes its outputs
#include REBUILD_SRC
#include <chrono>
#include <cstdio>
#include <fstream>
#include <string>
template <typename V> std::vector<V> load(const std::string& f, size_t n) {
  std::vector<V> v(n); std::ifstream in(f, std::ios::binary); in.read((char*)v.data(), n * sizeof(V)); return v; }
int main(int argc, char** argv) {
  std::string p = argv[1]; int reps = atoi(argv[2]);
  // meta: n K Kr R n_cx n_cy cap cell_x cell_y y_offset length skin
  int64_t n = atol(argv[3]), K = atol(argv[4]), Kr = atol(argv[5]), R = atol(argv[6]);
  Grid g{atol(argv[7]), atol(argv[8]), atol(argv[9]), atof(argv[10]), atof(argv[11]), atof(argv[12]), atof(argv[13]), atof(argv[14])};
  auto pos = load<float>(p + "_pos.bin", 2 * n), rad = load<float>(p + "_rad.bin", n), mass = load<float>(p + "_mass.bin", n);
  auto mob = load<int32_t>(p + "_mob.bin", n); auto nbr0 = load<int32_t>(p + "_nbr.bin", K * R); auto bond = load<float>(p + "_bond.bin", K * R);
  std::vector<int32_t> nbr(K * R), rev_slot(Kr * R), rev_row(Kr * R), src(K * R);
  std::vector<float> nb_rad(K * R), nb_mass(K * R); std::vector<char> nb_mob(K * R); bool over = false;
  // shift positions slightly so the table changes as in a real rebuild: use as is (old table from the last build)
  std::vector<double> ts; int32_t err = 0;
  for (int r = 0; r < reps; ++r) {
    auto t0 = std::chrono::steady_clock::now();
    err = Rebuild<float>(g, n, K, Kr, K, R, pos.data(), rad.data(), mass.data(), mob.data(), nbr0.data(), bond.data(), 4,
                  nbr.data(), nb_rad.data(), nb_mass.data(), (bool*)nb_mob.data(), rev_slot.data(), rev_row.data(), &over, src.data());
    ts.push_back(std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
  }
  std::sort(ts.begin(), ts.end());
  printf("median %.1f us  min %.1f us  err %d over %d\n", 1e6 * ts[ts.size() / 2], 1e6 * ts[0], err, int(over));
  std::ofstream o(p + "_out_" + argv[15] + ".bin", std::ios::binary);
  auto w = [&](auto& v) { o.write((char*)v.data(), v.size() * sizeof(v[0])); };
  w(nbr); w(nb_rad); w(nb_mass); w(nb_mob); w(rev_slot); w(rev_row); w(src); o.write((char*)&over, 1); o.write((char*)&err, 4);
}
