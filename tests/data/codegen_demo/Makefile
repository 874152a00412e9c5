# Makefile for the generated RBF feedforward code (piezo_opt.codegen)
CC ?= cc
CFLAGS ?= -O2 -Wall -Wextra
LDLIBS = -lm
SRC = rbf_update.c rbf_feedforward.c
HDR = rbf_update.h rbf_feedforward.h rbf_config.h rbf_params.h

all: main_example librbf.so

main_example: main_example.c $(SRC) $(HDR)
	$(CC) $(CFLAGS) -o $@ main_example.c $(SRC) $(LDLIBS)

librbf.so: $(SRC) $(HDR)
	$(CC) $(CFLAGS) -fPIC -shared -o $@ $(SRC) $(LDLIBS)

%.o: %.c $(HDR)
	$(CC) $(CFLAGS) -c -o $@ $<

clean:
	rm -f main_example librbf.so *.o

.PHONY: all clean
