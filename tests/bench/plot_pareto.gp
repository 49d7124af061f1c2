# Error against frame time for every row of quality.csv (quality_bench), one colour per dataset,
# the Pareto front of each dataset as a line, the presets labelled. Left: the percentage of
# pixels whose CIE76 colour difference from the CPU reference exceeds 2; right: RMSE (8-bit RGB).
#
#   gnuplot -e "dir='tests/bench/results'; datasets='phantom philips_dwi'" tests/bench/plot_pareto.gp
#
# quality_bench --plot runs this itself. Needs gnuplot with the pngcairo terminal (gnuplot-nox).

if (!exists("dir")) dir = "tests/bench/results"
if (!exists("datasets")) datasets = "phantom philips_dwi"
q = dir."/quality.csv"
front = dir."/pareto_front.csv"

set datafile separator ","
set datafile missing "nan"
set terminal pngcairo size 1500,640 enhanced font "DejaVu Sans,10"
set output dir."/pareto.png"

# quality.csv: 1 dataset 2 preset 3 knob 4 value 5 width 6 height 7 ms_median 8 ms_p95
#              9 rmse 10 psnr_db 11 max_abs_err 12 pct_pixels_de_gt_2
# pareto_front.csv: 1 dataset 2 metric 3 ms_median 4 error 5 preset 6 knob 7 value
is(ds) = strcol(1) eq ds
# Zero errors cannot be drawn on the log axes: they are drawn at the floor (the bottom edge).
floor_pct = 0.0001
floor_rmse = 0.01
lift(v, f) = v > f ? v : f
label(ds) = is(ds) && strcol(3) eq "preset" ? strcol(4) : ""
short(ds) = is(ds) && strcol(3) ne "preset" ? strcol(3)[1:3]."=".strcol(4) : ""

array colours[4] = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd"]

set grid xtics ytics mxtics mytics lc rgb "#dddddd"
set logscale xy
set key top right box opaque
set xlabel "frame time, median over the orbit (ms)"
set pointsize 1.3

set multiplot layout 1,2 title "tensorcast GPU ray caster: error against the CPU reference vs. frame time (presets labelled; lines: Pareto fronts)"

set ylabel "pixels with {/Symbol D}E*_{ab} > 2 (%)"
set title "colour difference (CIE76, sRGB, D65)"
set yrange [floor_pct:*]
plot for [i=1:words(datasets)] q skip 1 using (is(word(datasets,i)) ? $7 : NaN):(lift($12, floor_pct)) \
         with points pt 7 lc rgb colours[i] title word(datasets,i) noenhanced, \
     for [i=1:words(datasets)] front skip 1 \
         using (is(word(datasets,i)) && strcol(2) eq "pct_pixels_de_gt_2" ? $3 : NaN):(lift($4, floor_pct)) \
         with lines lw 2 lc rgb colours[i] notitle, \
     for [i=1:words(datasets)] q skip 1 using 7:(lift($12, floor_pct)):(label(word(datasets,i))) \
         with labels offset 0.6,0.9 left font ",10" tc rgb colours[i] notitle, \
     for [i=1:words(datasets)] q skip 1 using 7:(lift($12, floor_pct)):(short(word(datasets,i))) \
         with labels offset 0.5,-0.6 left font ",7" tc rgb "#777777" notitle

set ylabel "RMSE (8-bit RGB levels)"
set title "RMSE"
set yrange [floor_rmse:*]
plot for [i=1:words(datasets)] q skip 1 using (is(word(datasets,i)) ? $7 : NaN):(lift($9, floor_rmse)) \
         with points pt 7 lc rgb colours[i] title word(datasets,i) noenhanced, \
     for [i=1:words(datasets)] front skip 1 \
         using (is(word(datasets,i)) && strcol(2) eq "rmse" ? $3 : NaN):(lift($4, floor_rmse)) \
         with lines lw 2 lc rgb colours[i] notitle, \
     for [i=1:words(datasets)] q skip 1 using 7:(lift($9, floor_rmse)):(label(word(datasets,i))) \
         with labels offset 0.6,0.9 left font ",10" tc rgb colours[i] notitle, \
     for [i=1:words(datasets)] q skip 1 using 7:(lift($9, floor_rmse)):(short(word(datasets,i))) \
         with labels offset 0.5,-0.6 left font ",7" tc rgb "#777777" notitle

unset multiplot
